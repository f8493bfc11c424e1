"""rosbag2 recording and reading of simulator episodes through rosbags (pure Python, no rclpy needed)."""
