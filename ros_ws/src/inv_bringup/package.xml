<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>inv_bringup</name>
  <version>0.1.0</version>
  <description>In-process runner, scenarios, recorder, replay and operator CLI.</description>
  <maintainer email="dev@example.com">inv suite developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>inv_core</exec_depend>
  <exec_depend>inv_interfaces</exec_depend>
  <exec_depend>inv_sim</exec_depend>
  <exec_depend>inv_controller</exec_depend>
  <exec_depend>inv_admission</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>inv_certificate</exec_depend>
  <exec_depend>inv_ros</exec_depend>
  <exec_depend>inv_bag</exec_depend>
  <exec_depend>inv_analysis</exec_depend>
  <exec_depend>inv_feeder</exec_depend>
  <exec_depend>inv_grid</exec_depend>
  <exec_depend>domain_coordinator</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
