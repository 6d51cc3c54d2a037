<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS settings the ROS QoS profiles cannot say; `dgn-routing launch` points
     FASTDDS_DEFAULT_PROFILES_FILE here unless you set your own. A router process waits at
     exit until its last reports are acknowledged (the recorder must have them), and a reader
     acknowledges on the writer's heartbeat: 3 s by default, so every exit waited up to 2 s. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="/dgn/reports">
      <times>
        <heartbeat_period><sec>0</sec><nanosec>100000000</nanosec></heartbeat_period>
      </times>
    </data_writer>
  </profiles>
</dds>
