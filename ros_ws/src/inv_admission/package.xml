<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>inv_admission</name>
  <version>0.1.0</version>
  <description>Setpoint admission: the admission core (request -> certificate -> scheduled setpoint) and its service node. The certificate itself is inv_certificate.</description>
  <maintainer email="dev@example.com">inv suite developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>inv_core</exec_depend>
  <exec_depend>inv_auth</exec_depend>
  <exec_depend>inv_identify</exec_depend>
  <exec_depend>inv_interfaces</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>inv_certificate</exec_depend>
  <exec_depend>inv_ros</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
