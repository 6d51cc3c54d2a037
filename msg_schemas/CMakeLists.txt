cmake_minimum_required(VERSION 3.8)
project(dgn_routing_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)

file(GLOB _msgs RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} msg/*.msg)
file(GLOB _srvs RELATIVE ${CMAKE_CURRENT_SOURCE_DIR} srv/*.srv)
rosidl_generate_interfaces(${PROJECT_NAME} ${_msgs} ${_srvs})

# The wheels' exported generator_py targets may point at the wheel builder's Python and
# NumPy include folders: point them at this interpreter's (see ros2-wheels.md).
find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module NumPy)
get_directory_property(_imported IMPORTED_TARGETS)
foreach(_t ${_imported})
  if(_t MATCHES "__rosidl_generator_py$")
    set_property(TARGET ${_t} PROPERTY INTERFACE_INCLUDE_DIRECTORIES
                 "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
