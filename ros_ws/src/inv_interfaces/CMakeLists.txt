cmake_minimum_required(VERSION 3.8)
project(inv_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/PlantParams.msg"
  "msg/Measurement.msg"
  "msg/Command.msg"
  "msg/VoltageTruth.msg"
  "msg/Certificate.msg"
  "msg/PlanSegment.msg"
  "msg/Setpoint.msg"
  "msg/Decision.msg"
  "msg/SetpointAck.msg"
  "msg/VoltageEnvelope.msg"
  "msg/AchievableRegion.msg"
  "msg/DecisionRow.msg"
  "msg/DecisionTable.msg"
  "msg/Share.msg"
  "msg/BusVoltage.msg"
  "msg/BusVoltages.msg"
  "msg/WriteWindow.msg"
  "srv/RequestSetpoint.srv"
  "srv/RequestFleet.srv"
  "srv/ReserveSetpoint.srv"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
