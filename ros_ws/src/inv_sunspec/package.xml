<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>inv_sunspec</name>
  <version>0.1.0</version>
  <description>SunSpec Modbus maps from pysunspec2 model definitions, point codec and client (ROS-free).</description>
  <maintainer email="dev@example.com">inv suite developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-pymodbus</exec_depend>
  <exec_depend>python3-sunspec2</exec_depend>
  <exec_depend>inv_core</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
