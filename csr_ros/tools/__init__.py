"""Command-line tools that stand in for ros2cli and launch: csr_launch, csr_echo, csr_demo."""
