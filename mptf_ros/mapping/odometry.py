"""LiDAR odometry for bags without an odometry topic: KISS-ICP on the clouds, deskewed.

:class:`LidarOdometry` wraps KISS-ICP's Python API (``kiss_icp.kiss_icp.KissICP``) for one
stream of scans. Raw sweeps are deskewed with their per-point times under KISS-ICP's own
constant-velocity model (its ``Preprocessor``), and each pose is given at the scan's stamp
(KISS-ICP's own poses refer to the last point of a sweep). :func:`point_times` reads the
per-point time field of a ``PointCloud2`` in the drivers' conventions (Velodyne ``time`` f32
seconds, Ouster ``t`` u32 nanoseconds, Hesai / RoboSense / Livox ``timestamp`` f64, absolute
seconds or nanoseconds) as seconds since the header stamp, for exactly the points that
``pointcloud.cloud_from_msg`` keeps. No ROS import.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mptf_ros.poses import stamp_ns
from mptf_ros.sensors.pointcloud import kept_field_values
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["LidarOdometry", "OdometryCheck", "OdometryError", "point_times", "TIME_FIELDS", "UNTRUSTED_THRESHOLD_M"]

#: Per-point time fields, in the order they are looked for.
TIME_FIELDS = ("time", "t", "timestamp")

#: KISS-ICP's adaptive threshold (m) beyond which its odometry is not to be trusted. Measured on
#: ``mptf simulate --town-seed 7 --sensor nuscenes --frames 300`` (docs/slam.md): every scan
#: (``--stride 1``, 0.36 m apart) stays at 0.5-1.45 m after the first scans (which start at
#: KISS-ICP's initial 2 m), APE 0.09 m; every 10th scan (3.5 m and up to 16 degrees apart)
#: passes 3 m in the first turn and stays at 5-7 m, APE 30 m.
UNTRUSTED_THRESHOLD_M = 3.0

#: A sweep whose times span less than this (s) is treated as compensated (no deskew): KISS-ICP
#: normalises times by their span and aborts the process on a zero span.
MIN_TIME_SPAN_S = 1e-6


class OdometryError(RuntimeError):
    """Odometry cannot run (KISS-ICP missing, bad input)."""


def point_times(msg: Any, intensity_field: str | None = "intensity") -> np.ndarray | None:
    """Per-point times of a PointCloud2 (rclpy or rosbags), in seconds since its header stamp.

    The first of ``TIME_FIELDS`` the message has is read; ``None`` when it has none. The
    points are those ``cloud_from_msg(msg, intensity_field)`` keeps, in the same order
    (:func:`~mptf_ros.sensors.pointcloud.kept_field_values`). Units: integer fields are
    nanoseconds, float fields seconds unless their values exceed 1e12 (nanoseconds); values
    beyond a day are absolute times and get the stamp subtracted.
    """
    by_name = {f.name: f for f in msg.fields}
    name = next((n for n in TIME_FIELDS if n in by_name), None)
    if name is None:
        return None
    raw, dtype = kept_field_values(msg, name, intensity_field)
    return _seconds_since_stamp(raw.astype(np.float64), dtype.kind != "f", stamp_ns(msg.header) * 1e-9)


def _seconds_since_stamp(values: np.ndarray, integer: bool, stamp_s: float) -> np.ndarray:
    if values.size == 0:
        return values
    typical = float(np.median(np.abs(values)))
    seconds = values * 1e-9 if integer or typical > 1e12 else values
    if float(np.median(np.abs(seconds))) > 86_400.0:  # absolute time (Hesai, Livox): relative to the stamp
        seconds = seconds - stamp_s
    return seconds


def _se3_power(T: np.ndarray, fraction: float) -> np.ndarray:
    """``T ** fraction`` on SE(3) (exp of the scaled log): the share of a constant-velocity motion."""
    import gtsam

    return np.asarray(gtsam.Pose3.Expmap(fraction * gtsam.Pose3.Logmap(gtsam.Pose3(T))).matrix())


class LidarOdometry:
    """KISS-ICP odometry of one scan stream: ``register(xyz, times, stamp_s) -> 4x4 pose``.

    Poses are LiDAR poses in the odometry frame, at each scan's stamp. The first scan's pose
    is the identity; with no motion estimate yet it is neither deskewed nor moved back to its
    stamp, so it refers to the end of its sweep (as KISS-ICP's own first pose). With per-point ``times`` (seconds since the stamp) spanning more than
    ``MIN_TIME_SPAN_S`` and ``deskew``, the sweep is deskewed with the motion KISS-ICP
    predicts over the sweep's own span (scaled from the last inter-scan motion, so dropped or
    skipped scans do not over-correct). ``deskewed`` then holds the last scan's points in the
    frame of the returned pose, in input order (for maps and place recognition).

    How far to trust it: after each scan ``threshold`` is KISS-ICP's adaptive threshold (m;
    the root mean square of its motion model's errors so far, each a translation plus the
    rotation's arc at ``max_range``; correspondences are sought within three of it), and
    ``model_deviation`` the correction the registration made to the constant-velocity
    prediction (4x4).

    Args:
        max_range, min_range: metres; points outside are not registered (``min_range`` drops
            the own vehicle's returns).
        voxel_size: metres, KISS-ICP's map voxel; ``None``: its default, ``max_range / 100``.
        deskew: use per-point times when given.
        max_threads: KISS-ICP's threads; 0: all cores.
    """

    def __init__(self, max_range: float = 100.0, min_range: float = 1.0, voxel_size: float | None = None,
                 deskew: bool = True, max_threads: int = 0) -> None:
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
            from kiss_icp.preprocess import Preprocessor
        except ImportError as err:
            raise OdometryError(f"KISS-ICP is not installed (pip install -r requirements.txt): {err}") from err
        if not 0.0 <= min_range < max_range or (voxel_size is not None and voxel_size <= 0) or max_threads < 0:
            raise OdometryError(f"need 0 <= min_range < max_range, voxel_size > 0, max_threads >= 0; got "
                                f"{min_range}, {max_range}, {voxel_size}, {max_threads}")
        voxel = float(voxel_size) if voxel_size is not None else max_range / 100.0
        # Deskewing happens here (below); KISS-ICP registers the already deskewed sweep.
        config = KISSConfig(
            data={"max_range": float(max_range), "min_range": float(min_range), "deskew": False},
            mapping={"voxel_size": voxel},
            registration={"max_num_threads": int(max_threads)},
        )
        self.config = config
        self.deskew = bool(deskew)
        self._kiss = KissICP(config)
        # Every point kept, in order, so the deskewed sweep lines up with the input's intensities.
        self._deskewer = Preprocessor(max_range=np.inf, min_range=-1.0, deskew=True, max_num_threads=int(max_threads))
        self._last_stamp: float | None = None
        self._interval: float | None = None
        self.deskewed: np.ndarray = np.zeros((0, 3))
        self.frames = 0
        self.deskewed_frames = 0
        self.threshold = float(self._kiss.adaptive_threshold.get_threshold())
        self.model_deviation = np.eye(4)

    @classmethod
    def for_sensor(cls, sensor: SensorConfig, **settings: Any) -> LidarOdometry:
        """Ranges from a sensor preset: its ``min_range`` (own vehicle) and 100 m."""
        settings.setdefault("min_range", sensor.min_range)
        settings.setdefault("max_range", max(100.0, sensor.max_range))
        return cls(**settings)

    def register(self, xyz: np.ndarray, times: np.ndarray | None = None, stamp_s: float | None = None) -> np.ndarray:
        """Register one scan; return its LiDAR pose (4x4) at ``stamp_s`` (time 0 of ``times``).

        ``stamp_s`` (seconds) gives the interval between scans; without it scans are taken to
        follow each other without a gap (one sweep apart).
        """
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.isfinite(xyz).all():
            raise OdometryError(f"xyz must be finite (N, 3), got shape {xyz.shape}")
        if stamp_s is not None and self._last_stamp is not None:
            if stamp_s <= self._last_stamp:
                raise OdometryError(f"scan stamps must increase: {stamp_s} after {self._last_stamp}")
            self._interval = float(stamp_s) - self._last_stamp
        span, t_ref = 0.0, 0.0
        if self.deskew and times is not None:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
            if times.shape != (len(xyz),):
                raise OdometryError(f"{len(times)} point times for {len(xyz)} points")
            if len(times) and np.isfinite(times).all():
                span = float(times.max() - times.min())
        if span > MIN_TIME_SPAN_S:
            t_ref = float(times.max())  # type: ignore[union-attr]
            interval = self._interval if self._interval else span
            sweep_motion = _se3_power(self._kiss.last_delta, span / interval)
            points = self._deskewer.preprocess(xyz, times, sweep_motion)  # in the frame at t_ref
            self.deskewed_frames += 1
        else:
            points = xyz
        prediction = self._kiss.last_pose @ self._kiss.last_delta  # KISS-ICP's own initial guess
        self._kiss.register_frame(points, np.zeros(0))
        pose_ref = np.asarray(self._kiss.last_pose, dtype=np.float64)
        self.model_deviation = np.linalg.inv(prediction) @ pose_ref
        self.threshold = float(self._kiss.adaptive_threshold.get_threshold())
        pose = pose_ref
        if t_ref != 0.0:
            # back from the last point's time to the stamp along the newest motion estimate
            interval = self._interval if self._interval else span
            pose = pose_ref @ _se3_power(self._kiss.last_delta, -t_ref / interval)
        if points is xyz:
            self.deskewed = xyz
        else:
            rel = np.linalg.inv(pose) @ pose_ref
            self.deskewed = points @ rel[:3, :3].T + rel[:3, 3]
        if stamp_s is not None:
            self._last_stamp = float(stamp_s)
        self.frames += 1
        return pose


class OdometryCheck:
    """Watches a :class:`LidarOdometry` scan by scan and says when its poses cannot be trusted.

    The sign is KISS-ICP's own adaptive threshold (``LidarOdometry.threshold``): the root mean
    square of the corrections its constant-velocity model needed. It stays well under a metre
    when consecutive clouds overlap and move smoothly, and grows to metres when they are too
    far apart for the model (clouds dropped from the bag, a low rate in sharp turns), where
    KISS-ICP then seeks correspondences metres apart and drifts by tens of metres. Above
    ``limit_m`` at any scan: a warning (:meth:`warning`). Not seen: a bag that starts in
    motion with clouds far apart, where KISS-ICP (which starts at rest) registers the first
    few clouds metres short without a large correction; a turn later gives it away.
    """

    def __init__(self, limit_m: float = UNTRUSTED_THRESHOLD_M) -> None:
        self.limit_m = float(limit_m)
        self.thresholds: list[float] = []
        self.stamps: list[float] = []
        self.turns_deg: list[float] = []
        self.model_errors_m: list[float] = []
        self.max_range = 100.0

    def add(self, odometry: LidarOdometry, stamp_s: float) -> None:
        """Record the scan ``odometry`` just registered."""
        from mptf_ros.poses import rotation_angle

        delta, deviation = np.asarray(odometry._kiss.last_delta), odometry.model_deviation
        self.max_range = float(odometry.config.data.max_range)
        self.thresholds.append(odometry.threshold)
        self.stamps.append(float(stamp_s))
        self.turns_deg.append(float(np.degrees(rotation_angle(delta))))
        # KISS-ICP's own measure of a model error: the translation plus the rotation's arc at max range
        arc = 2.0 * self.max_range * np.sin(rotation_angle(deviation) / 2.0)
        self.model_errors_m.append(float(np.linalg.norm(deviation[:3, 3]) + arc))

    @property
    def over(self) -> list[int]:
        """Indices of the scans whose threshold was over ``limit_m``."""
        return [i for i, t in enumerate(self.thresholds) if t > self.limit_m]

    def summary(self) -> dict[str, Any] | None:
        """What ``summary.json`` says per session (None before any scan)."""
        if not self.thresholds:
            return None
        th = np.asarray(self.thresholds)
        over = self.over
        return {
            "kiss_icp_threshold_m": {"median": round(float(np.median(th)), 3),
                                     "p95": round(float(np.percentile(th, 95)), 3), "max": round(float(th.max()), 3)},
            "limit_m": self.limit_m,
            "clouds_over_limit": len(over),
            "first_over_limit": {"cloud": over[0], "stamp": self.stamps[over[0]]} if over else None,
            "interval_s_median": round(self._interval(), 4),
            "kiss_icp_turn_deg_max": round(float(max(self.turns_deg)), 2),
            "model_error_m_max": round(float(max(self.model_errors_m)), 3),
            "trusted": not over,
        }

    def warning(self) -> str | None:
        """One line when the odometry cannot be trusted, None otherwise."""
        over = self.over
        if not over:
            return None
        first = over[0]
        return (f"KISS-ICP odometry cannot be trusted: its adaptive threshold reached {max(self.thresholds):.1f} m "
                f"(over {self.limit_m:g} m first at cloud {first}, {self.stamps[first] - self.stamps[0]:.1f} s in; "
                f"{len(over)} of {len(self.thresholds)} clouds; consecutive overlapping clouds stay under 1.5 m): the "
                f"clouds are too far apart for its motion model ({self._interval():.2f} s between clouds, turns up to "
                f"{max(self.turns_deg):.0f} degrees between two). Give a bag with every scan, or --odom-topic.")

    def _interval(self) -> float:
        return float(np.median(np.diff(self.stamps))) if len(self.stamps) > 1 else 0.0
