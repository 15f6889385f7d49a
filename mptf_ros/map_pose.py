"""Where the robot is in a saved map: the pose a verified localisation candidate gives.

A map keyframe carries its LiDAR pose in the map frame (``mptf slam --save-map`` writes the
optimised ones; a node or replay that mapped with odometry stores the odometry's). A verified
candidate carries ``T_match_query``, the registration of the query cloud onto that keyframe's
cloud, in the base frame. So the query's LiDAR pose in the map is
``T_map_match @ T_match_query`` (LiDAR frames), and the robot's (base) pose is that times
``lidar_to_base``'s inverse.

The covariance is the registration's (:func:`~mptf_ros.verification.registration.registration_covariance`:
the inverse GICP Hessian scaled by the residual variance, floored at 5 cm and 0.5 degree),
which is expressed in the query LiDAR frame; it is rotated into the map frame (both the
translation and the rotation blocks), which is how ROS consumers (Nav2's ``/initialpose``,
robot_localization) read a ``PoseWithCovariance``: x, y, z, then rotations about the map's x,
y, z axes. The map keyframe's own pose is taken as exact. No ROS import here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.poses import invert, relative_in_lidar

__all__ = ["MapPose", "map_pose", "best_map_pose"]


@dataclass
class MapPose:
    """The robot's pose in the map at ``stamp_s`` (query keyframe ``query_id``) from map
    keyframe ``match_id``: ``pose`` (4x4, the base frame's) and ``covariance`` (6x6, x y z
    roll pitch yaw about the map's axes)."""

    stamp_s: float
    query_id: int
    match_id: int
    pose: np.ndarray
    covariance: np.ndarray


def map_pose(candidate: LoopCandidate, match_pose: np.ndarray | None, lidar_to_base: np.ndarray,
             covariance: np.ndarray | None) -> MapPose | None:
    """The map pose a verified ``candidate`` gives, from its map keyframe's LiDAR pose in the
    map (``match_pose``) and the registration's ``covariance`` (query LiDAR frame); None when
    the candidate has no pose or the keyframe none."""
    T = candidate.transform()
    if T is None or match_pose is None or covariance is None:
        return None
    lidar = np.asarray(match_pose, dtype=np.float64) @ relative_in_lidar(T, lidar_to_base)
    R = np.zeros((6, 6))
    R[:3, :3] = R[3:, 3:] = lidar[:3, :3]
    cov = R @ np.asarray(covariance, dtype=np.float64) @ R.T
    return MapPose(float(candidate.query_stamp), int(candidate.query_id), int(candidate.match_id), lidar @ invert(lidar_to_base),
                   0.5 * (cov + cov.T))


def best_map_pose(keyframe: Any, candidates: list[LoopCandidate], lidar_to_base: np.ndarray) -> MapPose | None:
    """The map pose of a keyframe's best verified candidate (the first that has one)."""
    poses = {int(m.keyframe_id): m.pose for m, _, _ in keyframe.matches}
    for c in candidates:
        found = map_pose(c, poses.get(int(c.match_id)), lidar_to_base, keyframe.covariances.get(int(c.match_id)))
        if found is not None:
            return found
    return None
