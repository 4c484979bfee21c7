<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>inv_fleet</name>
  <version>0.1.0</version>
  <description>A fleet of inverters: fleet description (YAML), the ROS-free dispatch of a total across inverters (max-min margin split, achievable-total bisection), the dispatcher's two-phase commit state machine, and the dispatcher node.</description>
  <maintainer email="dev@example.com">inv suite developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>inv_core</exec_depend>
  <exec_depend>inv_auth</exec_depend>
  <exec_depend>inv_certificate</exec_depend>
  <exec_depend>inv_feeder</exec_depend>
  <exec_depend>inv_interfaces</exec_depend>
  <exec_depend>inv_ros</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
