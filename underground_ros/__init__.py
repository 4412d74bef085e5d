"""underground_ros: resilient quadrotor flight through caves and mines (ROS 2 Jazzy)."""

__version__ = "0.1.0"
