# csr_ros parameters in ROS 2 --params-file format, one section per node: only the values that override a
# default. docs/nodes.md lists every parameter with its default and meaning; the algorithms' defaults are
# the shipped values (csr_ros/core: MapConfig, DetectionConfig, ChangeConfig), and the plain-Python commands
# read these sections too (csr_ros.config).

detector:
  ros__parameters: {}

graph_builder:
  ros__parameters: {}

change_detector:
  ros__parameters: {}

planner:
  ros__parameters: {}
