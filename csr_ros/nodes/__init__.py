"""The rclpy nodes, one small Node subclass per module: they translate messages, core and model compute."""
