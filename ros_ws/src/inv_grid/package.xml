<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>inv_grid</name>
  <version>0.1.0</version>
  <description>The grid node: solves the feeder's power flow (inv_feeder) every grid period from the loads and the fleet's measured P and Q, publishes each inverter's V_G (rate-limited between solves), the bus voltages and the solve cost on /diagnostics.</description>
  <maintainer email="dev@example.com">inv suite developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>inv_core</exec_depend>
  <exec_depend>inv_feeder</exec_depend>
  <exec_depend>inv_interfaces</exec_depend>
  <exec_depend>inv_ros</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
