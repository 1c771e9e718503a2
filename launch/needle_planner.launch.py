"""Start planner_node and simulation_node with their YAML parameters (and optionally RViz).

    ros2 launch needle_planner needle_planner.launch.py [scene_file:=/path/scene.yaml] [rviz:=true]

For a regular ROS 2 install (the PyPI wheels used by `make` ship no ``launch``); keep DDS on the
machine with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` when testing.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    """Both nodes with ``config/planner.yaml`` / ``config/simulation.yaml``; RViz on request."""
    share = get_package_share_directory("needle_planner")
    scene = LaunchConfiguration("scene_file")
    overrides = {"scene_file": scene}
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "scene_file", default_value="", description="scene YAML; empty = default scene"
            ),
            DeclareLaunchArgument("rviz", default_value="false", description="start RViz"),
            Node(
                package="needle_planner",
                executable="planner_node",
                name="planner_node",
                parameters=[os.path.join(share, "config", "planner.yaml"), overrides],
                output="screen",
            ),
            Node(
                package="needle_planner",
                executable="simulation_node",
                name="simulation_node",
                parameters=[os.path.join(share, "config", "simulation.yaml"), overrides],
                output="screen",
            ),
            Node(
                package="rviz2",
                executable="rviz2",
                name="rviz2",
                arguments=["-d", os.path.join(share, "rviz", "needle_planner.rviz")],
                condition=IfCondition(LaunchConfiguration("rviz")),
            ),
        ]
    )
