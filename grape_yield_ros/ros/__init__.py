"""ROS 2 side of the package: message conversions and the thin rclpy node wrappers."""
