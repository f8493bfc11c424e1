cmake_minimum_required(VERSION 3.16)
project(csr_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)

set(msg_files
  "msg/CameraView.msg"
  "msg/Detection.msg"
  "msg/DetectionArray.msg"
  "msg/AgentPose.msg"
  "msg/AgentStep.msg"
  "msg/LocalGraph.msg"
  "msg/SceneNode.msg"
  "msg/SceneEdge.msg"
  "msg/SceneGraph.msg"
  "msg/GraphUpdate.msg"
  "msg/AgentState.msg"
  "msg/StateTransition.msg"
  "msg/StateGraph.msg"
  "msg/MatchedObject.msg"
  "msg/ChangeReport.msg"
  "msg/ObjectPlan.msg"
  "msg/RearrangementPlan.msg"
)
set(srv_files
  "srv/GetSceneGraph.srv"
  "srv/SaveSceneGraph.srv"
  "srv/LoadSceneGraph.srv"
  "srv/PlanToNode.srv"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  ${srv_files}
  DEPENDENCIES std_msgs builtin_interfaces geometry_msgs
)

# The PyPI ROS wheels export their *__rosidl_generator_py targets with the include directories of the
# machine that built them (/opt/python/...). Re-point them at this interpreter's Python and NumPy headers.
# A native ROS install has correct paths already and is left untouched.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
get_property(imported_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(tgt IN LISTS imported_targets)
  if(tgt MATCHES "__rosidl_generator_py$")
    get_target_property(dirs ${tgt} INTERFACE_INCLUDE_DIRECTORIES)
    if(dirs AND NOT dirs MATCHES "^${Python3_INCLUDE_DIRS}")
      set_target_properties(${tgt} PROPERTIES
        INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
    endif()
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
