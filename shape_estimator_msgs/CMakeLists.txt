cmake_minimum_required(VERSION 3.8)
project(shape_estimator_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ShapeCertificate.msg"
  "msg/ShapeEstimate.msg"
  "msg/ShapeEstimateArray.msg"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs
)

# Building against the ROS 2 wheels from PyPI (what `make setup` does): their exported
# CMake targets name the Python and NumPy headers of the machine that built the wheels
# (/opt/python/cpXY-cpXY/...), which do not exist here, and CMake refuses to generate.
# Replace those paths with this interpreter's (found by rosidl_generate_interfaces above).
# On a full ROS install no target names such a path, and nothing changes.
get_directory_property(_imported_targets IMPORTED_TARGETS)   # CMake >= 3.21; else empty
set(_fixed_targets "")
foreach(_target IN LISTS _imported_targets)
  get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
  if(NOT _dirs)
    continue()
  endif()
  set(_kept_dirs "")
  set(_replaced FALSE)
  foreach(_dir IN LISTS _dirs)
    if(_dir MATCHES "^/opt/python/cp[0-9]+-cp[0-9]+/" AND NOT EXISTS "${_dir}")
      set(_replaced TRUE)
    else()
      list(APPEND _kept_dirs "${_dir}")
    endif()
  endforeach()
  if(_replaced)
    list(APPEND _kept_dirs ${Python3_INCLUDE_DIRS} ${Python3_NumPy_INCLUDE_DIRS})
    list(REMOVE_DUPLICATES _kept_dirs)
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept_dirs}")
    list(APPEND _fixed_targets ${_target})
  endif()
endforeach()
if(_fixed_targets)
  list(LENGTH _fixed_targets _count)
  message(STATUS "Python include paths of ${_count} imported targets replaced by this machine's "
    "(${Python3_INCLUDE_DIRS}; ${Python3_NumPy_INCLUDE_DIRS})")
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
