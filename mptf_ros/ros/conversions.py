"""ROS message <-> numpy conversions used by the nodes and the ROS tests."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Float64MultiArray, Header, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from mptf_ros.loop_candidates import LoopCandidate, encode

__all__ = [
    "time_msg",
    "cloud_to_msg",
    "candidates_msg",
    "lio_sam_msg",
    "markers_msg",
    "diagnostics_msg",
    "map_pose_msg",
    "odometry_msg",
]


def time_msg(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def cloud_to_msg(xyz: np.ndarray, intensity: np.ndarray | None, stamp: int, frame_id: str = "lidar") -> PointCloud2:
    """A packed PointCloud2 with float32 x, y, z, intensity (point_step 16)."""
    n = len(xyz)
    buf = np.zeros((n, 4), dtype="<f4")
    buf[:, :3] = xyz
    if intensity is not None:
        buf[:, 3] = intensity
    msg = PointCloud2()
    msg.header = Header(stamp=time_msg(stamp), frame_id=frame_id)
    msg.height, msg.width = 1, n
    msg.fields = [PointField(name=k, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, k in enumerate(("x", "y", "z", "intensity"))]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = False, 16, 16 * n, True
    msg.data = buf.tobytes()
    return msg


def candidates_msg(cands: Sequence[LoopCandidate]) -> Float64MultiArray:
    """The ``/mptf/loop_candidates`` message."""
    return encode(cands, Float64MultiArray(), dim_factory=MultiArrayDimension)


def lio_sam_msg(best: LoopCandidate) -> Float64MultiArray:
    """LIO-SAM / LVI-SAM external loop: ``[query_stamp, match_stamp]``."""
    return Float64MultiArray(data=[float(best.query_stamp), float(best.match_stamp)])


def markers_msg(pairs: Sequence[tuple[np.ndarray, np.ndarray]], frame_id: str, stamp: int, marker_id: int) -> MarkerArray:
    """One LINE_LIST marker joining every (query position, match position) pair."""
    m = Marker()
    m.header = Header(stamp=time_msg(stamp), frame_id=frame_id)
    m.ns, m.id, m.type, m.action = "mptf_loops", int(marker_id), Marker.LINE_LIST, Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x = 0.3
    m.color = ColorRGBA(r=1.0, g=0.2, b=0.1, a=0.9)
    for a, b in pairs:
        m.points.append(Point(x=float(a[0]), y=float(a[1]), z=float(a[2])))
        m.points.append(Point(x=float(b[0]), y=float(b[1]), z=float(b[2])))
    return MarkerArray(markers=[m])


def diagnostics_msg(name: str, values: dict[str, object], warn: str | None, stamp: int) -> DiagnosticArray:
    """A DiagnosticArray with one status: OK, or WARN with ``warn`` as the message."""
    status = DiagnosticStatus(
        level=DiagnosticStatus.WARN if warn else DiagnosticStatus.OK,
        name=name,
        message=warn or "running",
        hardware_id="mptf_ros",
        values=[KeyValue(key=k, value=_fmt(v)) for k, v in values.items()],
    )
    return DiagnosticArray(header=Header(stamp=time_msg(stamp)), status=[status])


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def map_pose_msg(pose: np.ndarray, covariance: np.ndarray, frame_id: str, stamp_ns: int) -> PoseWithCovarianceStamped:
    """The robot's pose in the map (4x4) with its 6x6 covariance (x y z roll pitch yaw)."""
    from mptf_ros.poses import quat_from_matrix

    msg = PoseWithCovarianceStamped()
    msg.header = Header(stamp=time_msg(stamp_ns), frame_id=frame_id)
    p = msg.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in pose[:3, 3])
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quat_from_matrix(pose[:3, :3])
    msg.pose.covariance = [float(v) for v in np.asarray(covariance, dtype=np.float64).reshape(36)]
    return msg


def odometry_msg(pose: np.ndarray, stamp_ns: int, frame_id: str = "odom", child_frame_id: str = "base_link") -> Odometry:
    """A ``nav_msgs/Odometry`` of a base pose (4x4) in the odometry frame."""
    from mptf_ros.poses import quat_from_matrix

    msg = Odometry()
    msg.header = Header(stamp=time_msg(stamp_ns), frame_id=frame_id)
    msg.child_frame_id = child_frame_id
    p = msg.pose.pose
    p.position.x, p.position.y, p.position.z = (float(v) for v in pose[:3, 3])
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quat_from_matrix(pose[:3, :3])
    return msg
