# Work around broken CMake exports of the ROS 2 Jazzy PyPI wheels.
#
# The imported targets <pkg>__rosidl_generator_py (std_msgs, builtin_interfaces,
# service_msgs, ...) carry INTERFACE_INCLUDE_DIRECTORIES from the wheel builder's
# machine:
#   /opt/python/cp311-cp311/include/python3.11
#   /opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include
# Those directories do not exist here and CMake refuses to generate. This file is
# injected into a project with -DCMAKE_PROJECT_INCLUDE=<this file>. It defers a
# walk over the directory's IMPORTED_TARGETS to the end of configure (when every
# find_package() has run) and replaces such paths by the include directory of the
# interpreter given in Python3_EXECUTABLE (sysconfig) and by numpy.get_include().
# Nothing on disk is patched, so a reinstall of the wheels needs no re-fix.
#
# Needs CMake >= 3.21 (cmake_language(DEFER ...) + IMPORTED_TARGETS).

cmake_minimum_required(VERSION 3.21)
include_guard(GLOBAL)

if(NOT DEFINED Python3_EXECUTABLE OR Python3_EXECUTABLE STREQUAL "")
  message(FATAL_ERROR
    "fix_wheel_exports.cmake: pass -DPython3_EXECUTABLE=<venv>/bin/python")
endif()

execute_process(
  COMMAND "${Python3_EXECUTABLE}" -c
    "import sysconfig, numpy; print(sysconfig.get_path('include')); print(numpy.get_include())"
  OUTPUT_VARIABLE _mhems_fix_out
  RESULT_VARIABLE _mhems_fix_rc
  OUTPUT_STRIP_TRAILING_WHITESPACE)
if(NOT _mhems_fix_rc EQUAL 0)
  message(FATAL_ERROR
    "fix_wheel_exports.cmake: ${Python3_EXECUTABLE} could not report its include dirs")
endif()
string(REPLACE "\n" ";" _mhems_fix_out "${_mhems_fix_out}")
list(GET _mhems_fix_out 0 MHEMS_FIX_PYTHON_INCLUDE)
list(GET _mhems_fix_out 1 MHEMS_FIX_NUMPY_INCLUDE)

function(mhems_fix_wheel_imported_targets)
  get_property(_targets DIRECTORY "${CMAKE_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  set(_fixed 0)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_new_dirs "")
    set(_changed FALSE)
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^/opt/python/cp[0-9]+-cp[0-9]+[a-z]*/include/python[0-9.]+$")
        list(APPEND _new_dirs "${MHEMS_FIX_PYTHON_INCLUDE}")
        set(_changed TRUE)
      elseif(_dir MATCHES "^/opt/python/.*/site-packages/numpy/(_core|core)/include$")
        list(APPEND _new_dirs "${MHEMS_FIX_NUMPY_INCLUDE}")
        set(_changed TRUE)
      else()
        list(APPEND _new_dirs "${_dir}")
      endif()
    endforeach()
    if(_changed)
      list(REMOVE_DUPLICATES _new_dirs)
      set_property(TARGET ${_target} PROPERTY INTERFACE_INCLUDE_DIRECTORIES "${_new_dirs}")
      math(EXPR _fixed "${_fixed} + 1")
    endif()
  endforeach()
  message(STATUS "fix_wheel_exports: fixed include dirs of ${_fixed} imported target(s) "
    "(python: ${MHEMS_FIX_PYTHON_INCLUDE}, numpy: ${MHEMS_FIX_NUMPY_INCLUDE})")
endfunction()

cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL mhems_fix_wheel_imported_targets)
