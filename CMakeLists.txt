cmake_minimum_required(VERSION 3.16)
project(cvdsfm_ros C CXX)

# When the ROS 2 packages come from pip wheels (no /opt/ros), find them through the Python
# that has ament_package: its prefix is four directories above ament_package/__init__.py.
# Harmless with a sourced system ROS 2, whose prefixes stay first.
find_package(Python3 REQUIRED COMPONENTS Interpreter)
execute_process(
  COMMAND "${Python3_EXECUTABLE}" -c
    "import ament_package, pathlib; print(pathlib.Path(ament_package.__file__).resolve().parents[4])"
  OUTPUT_VARIABLE CVDSFM_WHEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE
  RESULT_VARIABLE _cvdsfm_prefix_rc ERROR_QUIET)
if(_cvdsfm_prefix_rc EQUAL 0 AND EXISTS "${CVDSFM_WHEEL_PREFIX}/share/ament_cmake_core")
  list(APPEND CMAKE_PREFIX_PATH "${CVDSFM_WHEEL_PREFIX}")
  set(ENV{AMENT_PREFIX_PATH} "$ENV{AMENT_PREFIX_PATH}:${CVDSFM_WHEEL_PREFIX}")
endif()

option(CVDSFM_INSTALL_PYTHON_PACKAGE "Install the hand-written Python package and executables" ON)

find_package(ament_cmake REQUIRED)
find_package(ament_cmake_python REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

# Wheels built elsewhere export include directories of their build machine
# (e.g. /opt/python/cp311-cp311/...). Drop entries that do not exist here.
function(_cvdsfm_drop_missing_includes)
  get_property(_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(_t IN LISTS _targets)
    get_target_property(_dirs ${_t} INTERFACE_INCLUDE_DIRECTORIES)
    if(_dirs)
      set(_kept "")
      foreach(_d IN LISTS _dirs)
        if(_d MATCHES "^\\$<" OR EXISTS "${_d}")
          list(APPEND _kept "${_d}")
        endif()
      endforeach()
      set_target_properties(${_t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endforeach()
endfunction()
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
  foreach(_node IN LISTS CVDSFM_NODES)
    configure_file(cmake/node_entry.py.in "${CMAKE_CURRENT_BINARY_DIR}/exe/${_node}" @ONLY)
    install(PROGRAMS "${CMAKE_CURRENT_BINARY_DIR}/exe/${_node}" DESTINATION lib/${PROJECT_NAME})
  endforeach()
  configure_file(cmake/cli_entry.py.in "${CMAKE_CURRENT_BINARY_DIR}/exe/cvdsfm" @ONLY)
  install(PROGRAMS "${CMAKE_CURRENT_BINARY_DIR}/exe/cvdsfm" DESTINATION lib/${PROJECT_NAME})
endif()

install(DIRECTORY config launch DESTINATION share/${PROJECT_NAME})
install(FILES resource/${PROJECT_NAME} DESTINATION share/${PROJECT_NAME}/resource)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
