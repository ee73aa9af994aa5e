cmake_minimum_required(VERSION 3.8)
project(mhems_interfaces)

# Built against the ROS 2 Jazzy PyPI wheels: configure with
#   -DCMAKE_PREFIX_PATH=<venv> -DPython3_EXECUTABLE=<venv>/bin/python -DBUILD_TESTING=OFF
#   -DCMAKE_PROJECT_INCLUDE=<repo>/cmake/fix_wheel_exports.cmake
# (the Makefile does this through colcon).

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/DriveReference.msg"
  "msg/EmsCommand.msg"
  "msg/PlantState.msg"
  "msg/EmulationStats.msg"
  "msg/PolicyEvent.msg"
  "msg/RoutePreview.msg"
  "srv/LoadPolicy.srv"
  "srv/SetPaused.srv"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
