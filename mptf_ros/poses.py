"""The one home of the pose helpers: 4x4 matrices, quaternions, message stamps and poses,
interpolation, and odometry matched to clouds by stamp. No ROS import: messages (rclpy or
rosbags) are read through their attributes only."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["ODOM_TOLERANCE_S", "PoseBuffer", "pose_from_xyzrpy", "pose_from_xyzquat", "rotation_from_quat", "quat_from_matrix", "invert",
           "rotation_angle", "wrap_angle", "yaw_matrix", "yaw_of", "relative_in_base", "relative_in_lidar", "stamp_ns",
           "pose_of_msg", "interpolate_pose", "interpolate_poses"]


def pose_from_xyzrpy(values: Sequence[float]) -> np.ndarray:
    """4x4 from ``[x, y, z, roll, pitch, yaw]`` (R = Rz(yaw) Ry(pitch) Rx(roll), as ROS)."""
    if len(values) != 6:
        raise ValueError(f"need 6 numbers x, y, z, roll, pitch, yaw, got {len(values)}")
    x, y, z, roll, pitch, yaw = (float(v) for v in values)
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = [x, y, z]
    return T


def rotation_from_quat(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """3x3 rotation of a quaternion (normalised here); ``ValueError`` when it has no direction
    (zeros, NaN, inf)."""
    q = np.array([qx, qy, qz, qw], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has no direction")
    qx, qy, qz, qw = q / n
    return np.array([
        [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
    ])


def pose_from_xyzquat(x: float, y: float, z: float, qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """4x4 from a position and a (normalised here) quaternion."""
    T = np.eye(4)
    T[:3, :3] = rotation_from_quat(qx, qy, qz, qw)
    T[:3, 3] = [x, y, z]
    return T


def quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """``(qx, qy, qz, qw)`` of a rotation matrix, ``qw >= 0``."""
    m = np.asarray(R, dtype=np.float64)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    qa = np.array(q)
    qa /= np.linalg.norm(qa)
    if qa[3] < 0:
        qa = -qa
    return float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    R = np.asarray(T)[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ np.asarray(T)[:3, 3]
    return out


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of a rotation matrix (the 3x3 block of a 4x4 is taken)."""
    R = np.asarray(R)[:3, :3]
    return math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def wrap_angle(angle: float) -> float:
    """``angle`` (rad) wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_matrix(yaw: float) -> np.ndarray:
    """4x4 homogeneous rotation by ``yaw`` radians about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def yaw_of(T: np.ndarray) -> float:
    """Yaw (rad) of a 4x4 transform or 3x3 rotation: the heading of its x axis."""
    return math.atan2(float(T[1][0]), float(T[0][0]))


# A relative transform between two LiDAR poses and the same between the two base poses: with
# ``lidar_to_base`` = L (the LiDAR's pose in the base frame), base pose = LiDAR pose @ L^-1,
# so T_base = L @ T_lidar @ L^-1 (candidates carry T_match_query in the base frame).
def relative_in_base(T_lidar: np.ndarray, lidar_to_base: np.ndarray) -> np.ndarray:
    """``T_match_query`` between two LiDAR frames, expressed between their base frames."""
    L = np.asarray(lidar_to_base, dtype=np.float64)
    return L @ np.asarray(T_lidar, dtype=np.float64) @ invert(L)


def relative_in_lidar(T_base: np.ndarray, lidar_to_base: np.ndarray) -> np.ndarray:
    """The inverse of :func:`relative_in_base`: a base-frame ``T_match_query`` between the LiDAR frames."""
    L = np.asarray(lidar_to_base, dtype=np.float64)
    return invert(L) @ np.asarray(T_base, dtype=np.float64) @ L


def stamp_ns(header: Any) -> int:
    """Nanoseconds of a ``std_msgs/Header``'s stamp (rclpy or rosbags)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def pose_of_msg(msg: Any) -> np.ndarray:
    """4x4 pose of a ``nav_msgs/Odometry`` (``pose.pose``) or ``geometry_msgs/PoseStamped``
    (``pose``); ``ValueError`` for a quaternion without a direction."""
    p = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    return pose_from_xyzquat(p.position.x, p.position.y, p.position.z,
                             p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)


def interpolate_pose(t: float, t0: float, T0: np.ndarray, t1: float, T1: np.ndarray) -> np.ndarray:
    """Pose at ``t`` between ``(t0, T0)`` and ``(t1, T1)``: linear translation, slerp rotation;
    ``t`` outside ``[t0, t1]`` gives the nearer end."""
    from scipy.spatial.transform import Rotation

    if t1 <= t0:
        return T0.copy()
    a = min(max((t - t0) / (t1 - t0), 0.0), 1.0)
    delta = Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).as_rotvec()
    out = np.eye(4)
    out[:3, :3] = T0[:3, :3] @ Rotation.from_rotvec(a * delta).as_matrix()
    out[:3, 3] = (1.0 - a) * T0[:3, 3] + a * T1[:3, 3]
    return out


def interpolate_poses(times: np.ndarray, poses: np.ndarray, at: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses at the stamps ``at`` from samples ``(times, poses)`` (vectorised
    :func:`interpolate_pose`); returns (poses (M, 4, 4), valid (len(at),) bool). A stamp is
    valid inside the sampled span when its two bracketing samples are at most ``max_gap`` apart."""
    from scipy.spatial.transform import Rotation, Slerp

    times = np.asarray(times, dtype=np.float64)
    at = np.asarray(at, dtype=np.float64)
    if len(times) < 2 or np.any(np.diff(times) <= 0):
        raise ValueError("interpolate_poses needs at least two strictly increasing sample times")
    inside = (at >= times[0]) & (at <= times[-1])
    hi = np.clip(np.searchsorted(times, at, side="right"), 1, len(times) - 1)
    lo = hi - 1
    valid = inside & ((times[hi] - times[lo]) <= max_gap)
    sel = at[valid]
    out = np.tile(np.eye(4), (len(sel), 1, 1))
    if len(sel):
        slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
        out[:, :3, :3] = slerp(sel).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(sel, times, poses[:, k, 3])
    return out, valid


ODOM_TOLERANCE_S = 0.1
"""The largest stamp gap between a cloud and its odometry pose, by default (the node's
``odom_tolerance_s``, the bag readers' ``max_gap_s``)."""


class PoseBuffer:
    """Odometry poses by stamp; ``lookup(stamp)`` gives the nearest within ``tolerance_s``.

    Stamps may arrive out of order (they are kept sorted); ``max_size`` bounds memory on a
    long run (oldest dropped).
    """

    def __init__(self, tolerance_s: float = ODOM_TOLERANCE_S, max_size: int = 100_000) -> None:
        if tolerance_s < 0 or max_size < 1:
            raise ValueError("tolerance_s must be >= 0 and max_size >= 1")
        self.tolerance_s = float(tolerance_s)
        self.max_size = int(max_size)
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def newest_stamp(self) -> float | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp_s: float, pose: np.ndarray) -> None:
        i = bisect.bisect_right(self._stamps, stamp_s)
        self._stamps.insert(i, float(stamp_s))
        self._poses.insert(i, np.asarray(pose, dtype=np.float64))
        if len(self._stamps) > self.max_size:
            del self._stamps[0], self._poses[0]

    def lookup(self, stamp_s: float) -> np.ndarray | None:
        """The pose nearest to ``stamp_s``, or ``None`` when none lies within the tolerance."""
        if not self._stamps:
            return None
        i = bisect.bisect_left(self._stamps, stamp_s)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(self._stamps):
                gap = abs(self._stamps[j] - stamp_s)
                if gap <= self.tolerance_s and (best is None or gap < best[0]):
                    best = (gap, j)
        return None if best is None else self._poses[best[1]]
