"""ROS-free core: dynamics, worlds, signed distance fields, planning, control and learning.

Nothing under this package imports ``rclpy`` or a ROS message package (a test enforces it).
"""
