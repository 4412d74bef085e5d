# The project's own ROS 2 interfaces: the SDF grid, a flight's status and the fly-to-goal action.
# Built by the Makefile into the virtual environment (the wheels' ament prefix).
cmake_minimum_required(VERSION 3.16)
project(underground_ros_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/SignedDistanceField.msg"
  "msg/FlightStatus.msg"
  "action/FlyToGoal.action"
  DEPENDENCIES builtin_interfaces geometry_msgs std_msgs
)

include(${CMAKE_CURRENT_SOURCE_DIR}/../cmake/wheel_include_paths.cmake)
fix_wheel_include_paths()

ament_package()
