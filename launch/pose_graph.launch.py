"""Launch the pose_graph node with a parameter file on a ROS 2 Jazzy machine.

    ros2 launch mptf_ros pose_graph.launch.py params_file:=/path/to/my_params.yaml
    ros2 launch mptf_ros pose_graph.launch.py odom_topic:=/kiss/odometry min_fitness:=0.5
    ros2 launch mptf_ros pose_graph.launch.py robust_kernel:=huber loop_sigmas:=[0.3,0.03]

Every parameter of ``config/pose_graph.yaml`` (the default ``params_file``) may also be given
as ``name:=value``; only the ones given on the command line override the file, so a
``params_file`` of your own is honoured as it is.
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from mptf_ros.config import PoseGraphConfig, launch_overrides


def _node(context, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202 - launch's OpaqueFunction signature
    overrides = launch_overrides(PoseGraphConfig(), context.launch_configurations)
    params = [LaunchConfiguration("params_file").perform(context)]
    if overrides:
        params.append(overrides)
    return [Node(package="mptf_ros", executable="pose_graph", name="pose_graph", output="screen", parameters=params)]


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("mptf_ros")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "pose_graph.yaml"),
                              description="parameter file (every parameter documented there)"),
        OpaqueFunction(function=_node),
    ])
