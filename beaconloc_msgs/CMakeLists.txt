cmake_minimum_required(VERSION 3.8)
project(beaconloc_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

# The same .msg files the BeaconLoc server registers (server/protocol/ros2/interfaces.py).
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/LandmarkReading.msg"
  "msg/LandmarkReadings.msg"
  "msg/BeaconDetection.msg"
  "msg/BeaconDetections.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
