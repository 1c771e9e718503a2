"""Plain-Python core of needle_planner: scene → mesh → tissue FEM → needle insertion → planner.

Nothing in this package imports rclpy or any ROS message package (a test enforces it).
"""
