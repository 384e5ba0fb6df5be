cmake_minimum_required(VERSION 3.16)
project(cvdsfm_ros C CXX)

# ROS 2 packages from pip wheels (no /opt/ros) are found through the Python that has
# ament_package; harmless with a sourced system ROS 2. See cmake/ros_wheels.cmake.
include(cmake/ros_wheels.cmake)

option(CVDSFM_INSTALL_PYTHON_PACKAGE "Install the hand-written Python package" ON)

find_package(ament_cmake REQUIRED)
find_package(ament_cmake_python REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
_cvdsfm_drop_missing_includes()

file(GLOB _msg_files RELATIVE "${CMAKE_CURRENT_SOURCE_DIR}" CONFIGURE_DEPENDS msg/*.msg)
file(GLOB _srv_files RELATIVE "${CMAKE_CURRENT_SOURCE_DIR}" CONFIGURE_DEPENDS srv/*.srv)
rosidl_generate_interfaces(${PROJECT_NAME}
  ${_msg_files} ${_srv_files}
  DEPENDENCIES std_msgs sensor_msgs geometry_msgs builtin_interfaces)
_cvdsfm_drop_missing_includes()

# Nodes of the graph; each becomes lib/cvdsfm_ros/<exe> for `ros2 run`.
set(CVDSFM_NODES tile_server cross_view_prior feature_matcher mapper bag_player)

if(CVDSFM_INSTALL_PYTHON_PACKAGE)
  # rosidl_generator_py already installs a Python package named ${PROJECT_NAME}; merge the
  # hand-written one into the same directory instead of a second ament_python_install_package.
  _ament_cmake_python_get_python_install_dir()
  install(DIRECTORY cvdsfm_ros/ DESTINATION "${PYTHON_INSTALL_DIR}/${PROJECT_NAME}"
    PATTERN "__pycache__" EXCLUDE PATTERN "*.pyc" EXCLUDE)
endif()

# lib/cvdsfm_ros/<exe> for `ros2 run` and `ros2 launch`, on every install (also the pip route,
# where pip installs the Python package). They run the Python given to CMake (the venv's, not
# whatever `python3` PATH has); a path unfit for a #! line is exec'd through /bin/sh instead.
string(LENGTH "${Python3_EXECUTABLE}" _cvdsfm_py_len)
if(_cvdsfm_py_len LESS 120 AND Python3_EXECUTABLE MATCHES "^[A-Za-z0-9_./+-]+$")
  set(CVDSFM_EXE_HEADER "#!${Python3_EXECUTABLE}")
else()
  set(CVDSFM_EXE_HEADER "#!/bin/sh\n'''exec' \"${Python3_EXECUTABLE}\" \"$0\" \"$@\"\n' '''")
endif()
foreach(_node IN LISTS CVDSFM_NODES)
  configure_file(cmake/node_entry.py.in "${CMAKE_CURRENT_BINARY_DIR}/exe/${_node}" @ONLY)
  install(PROGRAMS "${CMAKE_CURRENT_BINARY_DIR}/exe/${_node}" DESTINATION lib/${PROJECT_NAME})
endforeach()
configure_file(cmake/cli_entry.py.in "${CMAKE_CURRENT_BINARY_DIR}/exe/cvdsfm" @ONLY)
install(PROGRAMS "${CMAKE_CURRENT_BINARY_DIR}/exe/cvdsfm" DESTINATION lib/${PROJECT_NAME})

install(DIRECTORY config launch DESTINATION share/${PROJECT_NAME})
install(FILES resource/${PROJECT_NAME} DESTINATION share/${PROJECT_NAME}/resource)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
