<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>inv_identify</name>
  <version>0.1.0</version>
  <description>Identification of the running plant's R and L from recorded measurements and commands, with intervals at a stated confidence, the parameter file the suite reads, and the plant alarm (ROS-free).</description>
  <maintainer email="dev@example.com">inv suite developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>inv_core</exec_depend>
  <exec_depend>inv_certificate</exec_depend>
  <exec_depend>inv_bag</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
