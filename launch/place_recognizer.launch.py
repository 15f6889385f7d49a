"""Launch the place_recognizer node with a parameter file on a ROS 2 Jazzy machine.

    ros2 launch mptf_ros place_recognizer.launch.py params_file:=/path/to/my_params.yaml
    ros2 launch mptf_ros place_recognizer.launch.py cloud_topic:=/velodyne_points sensor:=kitti
    ros2 launch mptf_ros place_recognizer.launch.py descriptor:=scan_context verification.icp:=false

Every parameter of ``config/place_recognizer.yaml`` (the default ``params_file``) may also be
given as ``name:=value``; only the ones given on the command line override the file, so a
``params_file`` of your own is honoured as it is. ``large_clouds:=true`` (the default) sets
FASTRTPS_DEFAULT_PROFILES_FILE to the shipped ``config/fastdds_large_clouds.xml`` for this node
(give the same profile to the LiDAR driver).

Ctrl-C of ``ros2 launch`` reaches the node as SIGINT; the node saves the map and exits. It is
given 60 s for that before launch escalates to SIGTERM (which the saving node ignores) and
30 s more before SIGKILL; a node that exits with a failure (a refused model or map, a final
save that failed) makes ``ros2 launch`` exit with status 1.
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, RegisterEventHandler, SetEnvironmentVariable
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from mptf_ros.config import RecognizerConfig, launch_overrides


def _node(context, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202 - launch's OpaqueFunction signature
    overrides = launch_overrides(RecognizerConfig(), context.launch_configurations)
    params = [LaunchConfiguration("params_file").perform(context)]
    if overrides:
        params.append(overrides)
    node = Node(package="mptf_ros", executable="place_recognizer", name="place_recognizer", output="screen",
                parameters=params, sigterm_timeout="60", sigkill_timeout="30")
    return [node, RegisterEventHandler(OnProcessExit(target_action=node, on_exit=_fail_on_error))]


def _fail_on_error(event, context):  # noqa: ANN001, ANN202 - launch's OnProcessExit signature
    """launch returns 0 whatever its processes did; an exception here makes it return 1, so a
    failed node shows in the exit status of ``ros2 launch`` (systemd, scripts, CI)."""
    if event.returncode != 0:
        raise RuntimeError(f"place_recognizer exited with status {event.returncode}")


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("mptf_ros")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=os.path.join(share, "config", "place_recognizer.yaml"),
                              description="parameter file (every parameter documented there)"),
        DeclareLaunchArgument("large_clouds", default_value="true",
                              description="use config/fastdds_large_clouds.xml (16 MB shared-memory segments)"),
        SetEnvironmentVariable("FASTRTPS_DEFAULT_PROFILES_FILE", os.path.join(share, "config", "fastdds_large_clouds.xml"),
                               condition=IfCondition(LaunchConfiguration("large_clouds"))),
        OpaqueFunction(function=_node),
    ])
