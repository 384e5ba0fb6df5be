# Find ROS 2 packages that come from pip wheels (no /opt/ros). Included by CMakeLists.txt and by
# the vendored interface packages in interfaces/. Harmless with a sourced system ROS 2, whose
# prefixes stay first.

# The wheels' prefix is four directories above ament_package/__init__.py.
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

# Wheels built elsewhere export include directories of their build machine
# (e.g. /opt/python/cp311-cp311/...). Drop entries that do not exist here; call it after the
# find_package() calls and again after rosidl_generate_interfaces().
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
