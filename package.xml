<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dgn_routing</name>
  <version>0.1.0</version>
  <description>Decentralized packet routing learned with graph-convolutional multi-agent
    reinforcement learning (DGN, MAPPER-style evolution), run as ROS 2 nodes.</description>
  <maintainer email="maintainers@dgn-routing.dev">dgn_routing maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>dgn_routing_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-networkx</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-cryptography</exec_depend>
  <!-- not every platform has a rosdep key for these: setup.py installs them from the package index -->
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-safetensors</exec_depend>
  <exec_depend>python3-pettingzoo</exec_depend>
  <exec_depend>python3-gymnasium</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <exec_depend>python3-mcap</exec_depend>
  <exec_depend>python3-tensorboard</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
