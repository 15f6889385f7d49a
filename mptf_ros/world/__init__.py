"""The synthetic LiDAR world: a procedural town, LiDAR models of the presets, drives with
revisits, and writers for KITTI folders and rosbag2 bags."""

from __future__ import annotations

from mptf_ros.world.materials import Kind, Mat
from mptf_ros.world.sensor import WORLD_SENSORS, LidarModel, Scan, scan
from mptf_ros.world.simulate import SimFrame, drive, simulate_drive
from mptf_ros.world.town import Road, Scene, Town, WorldError
from mptf_ros.world.trajectory import OdomDrift, drift_odometry, query_category, revisit_pairs
from mptf_ros.world.writers import read_kitti_poses, read_sensor_yaml, write_kitti, write_rosbag

__all__ = [
    "Town",
    "Scene",
    "Road",
    "WorldError",
    "LidarModel",
    "WORLD_SENSORS",
    "Scan",
    "scan",
    "SimFrame",
    "simulate_drive",
    "drive",
    "OdomDrift",
    "drift_odometry",
    "revisit_pairs",
    "query_category",
    "write_kitti",
    "write_rosbag",
    "read_sensor_yaml",
    "read_kitti_poses",
    "Kind",
    "Mat",
]
