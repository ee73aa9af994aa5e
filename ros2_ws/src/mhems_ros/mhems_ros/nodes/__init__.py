"""The ROS 2 nodes: thin rclpy adapters over the loops of ``mhems_ros.core``, one node per file."""
