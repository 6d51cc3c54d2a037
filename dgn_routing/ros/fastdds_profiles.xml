<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS settings no ROS QoS can name, applied by rmw_fastrtps to the publishers of the
     topics named here (dgn_routing.ros.common.init_ros points FASTRTPS_DEFAULT_PROFILES_FILE
     here unless it is set already). Everything else keeps Fast DDS's defaults. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <!-- A router process's last reports: before it exits it waits until every reader has
         acknowledged them, and readers acknowledge on a heartbeat. At Fast DDS's default
         period (3 s) that wait ran to its 2 s limit at every stop; at 100 ms it ends
         within a heartbeat. -->
    <!-- Every other writer: a reader that was stopped a while (a frozen process, a starved
         one) gets what it missed on the writer's next heartbeat. At the default 3 s, a
         process frozen past its lease took 0 to 3 s more to hear that the clock had taken
         it for down, and so to rejoin (measured: the tick's backlog came 2.1 s after it
         ran again). Heartbeats go only while a writer has samples not yet acknowledged. -->
    <publisher profile_name="dgn_default_publisher" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </publisher>
    <publisher profile_name="/dgn/reports">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </publisher>
  </profiles>
</dds>
