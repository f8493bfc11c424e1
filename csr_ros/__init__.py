"""csr_ros: Continuous Scene Representations (Gadre et al., CVPR 2022) as a ROS 2 node graph."""

__version__ = "0.1.0"
