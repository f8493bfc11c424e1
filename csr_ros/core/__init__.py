"""The ROS-free CSR core: numpy and scipy only (no rclpy, no torch)."""
