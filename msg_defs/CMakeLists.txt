cmake_minimum_required(VERSION 3.16)
project(needle_planner_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(nav_msgs REQUIRED)
find_package(action_msgs REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/InsertionPlan.msg"
  "msg/InsertionLimits.msg"
  "srv/PlanInsertion.srv"
  "srv/ExecutePlan.srv"
  "action/PlanInsertion.action"
  DEPENDENCIES geometry_msgs nav_msgs action_msgs builtin_interfaces std_msgs
)

# Workaround for the ROS 2 wheels from PyPI (see GUIDE.md section 5): their exported
# <pkg>::<pkg>__rosidl_generator_py targets list the Python and NumPy include directories of
# the machine the wheels were built on, which do not exist here, so CMake's generate step
# fails. Point those imported targets at the include directories found on this machine.
# On a regular ROS 2 install the listed directories exist and nothing is changed.
find_package(Python3 COMPONENTS Interpreter Development.Module NumPy)
if(Python3_FOUND AND Python3_NumPy_FOUND)
  foreach(_dep IN ITEMS geometry_msgs nav_msgs action_msgs builtin_interfaces std_msgs
                        unique_identifier_msgs service_msgs)
    set(_target "${_dep}::${_dep}__rosidl_generator_py")
    if(TARGET ${_target})
      get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
      set(_missing FALSE)
      foreach(_dir IN LISTS _dirs)
        if(NOT EXISTS "${_dir}")
          set(_missing TRUE)
        endif()
      endforeach()
      if(_missing)
        message(STATUS "needle_planner_msgs: overriding include dirs of ${_target}")
        set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES
          "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
      endif()
    endif()
  endforeach()
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
