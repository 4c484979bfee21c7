<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>inv_feeder</name>
  <version>0.1.0</version>
  <description>ROS-free feeder core: feeder description (YAML), pandapower network and power flow, sound per-inverter V_G bounds over the capability boxes and the load scenarios, the network check of a fleet dispatch, the OPF anchor (pandapower.runopp).</description>
  <maintainer email="dev@example.com">inv suite developers</maintainer>
  <license>Apache-2.0</license>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <test_depend>python3-pytest</test_depend>
  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
