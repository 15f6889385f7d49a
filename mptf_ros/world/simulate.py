"""One drive through a town: poses, drifting odometry and a simulated scan per frame."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from mptf_ros.world.sensor import LidarModel, scan
from mptf_ros.world.town import Town, WorldError
from mptf_ros.world.trajectory import OdomDrift, build_path, drift_odometry, drive_poses, plan_route

__all__ = ["SimFrame", "simulate_drive", "drive", "lidar_model", "MOUNT_HEIGHT_RANGE", "EPOCH_NS", "SESSION_GAP_NS"]

#: Stamp of the first frame of session 0 (2026-01-05 09:00 UTC); sessions are a day apart.
EPOCH_NS = 1_767_603_600_000_000_000
SESSION_GAP_NS = 86_400_000_000_000


@dataclass
class SimFrame:
    """One simulated scan. ``xyz`` in the sensor frame (x forward, y left, z up), ``intensity`` in
    the preset's raw units, ``pose`` the exact LiDAR pose in the town frame (z up),
    ``odom_pose`` the same with odometry drift. ``ring`` (0 = top beam), ``time`` (s since the
    sweep start, the column's firing time) and ``kind`` (object kind hit, -1 ego roof) per point.
    ``motion_distortion``: the points are raw (each in the frame of its firing time), else
    every point is exact in the frame of ``pose``."""

    index: int
    stamp_ns: int
    xyz: np.ndarray
    intensity: np.ndarray
    pose: np.ndarray
    odom_pose: np.ndarray
    session: int
    sensor: str = "nuscenes"
    ring: np.ndarray | None = None
    time: np.ndarray | None = None
    kind: np.ndarray | None = None
    motion_distortion: bool = False

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


#: Mount heights the world accepts (m above the road): a low robot to a van roof.
MOUNT_HEIGHT_RANGE = (0.2, 4.0)


def lidar_model(sensor: str, mount_height: float | None = None) -> LidarModel:
    """The world's LiDAR model of preset ``sensor``, at ``mount_height`` metres above the road
    (None: the preset's own)."""
    model = LidarModel.preset(sensor)
    if mount_height is None:
        return model
    low, high = MOUNT_HEIGHT_RANGE
    if not low <= float(mount_height) <= high:
        raise WorldError(f"mount height must be within {low:g}..{high:g} m, got {mount_height}")
    return replace(model, mount_height=float(mount_height))


def drive(town: Town, sensor: str = "nuscenes", frames: int = 100, session: int = 0, seed: int | None = None,
          route: str = "loop", speed: float = 9.5, stride: int = 1, time_offset_s: float = 0.0,
          mount_height: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Only the trajectory of :func:`simulate_drive`: LiDAR poses (F, 4, 4) and times (F,) in s.

    ``time_offset_s`` gives the poses that much later on the same drive (e.g. sweep ends)."""
    model = lidar_model(sensor, mount_height)
    if frames < 1:
        raise WorldError(f"frames must be >= 1, got {frames}")
    if stride < 1:
        raise WorldError(f"stride must be >= 1, got {stride}")
    if not 1.0 <= speed <= 30.0:
        raise WorldError(f"speed must be within 1..30 m/s, got {speed}")
    n = (frames - 1) * stride + 1
    length = (n / model.scan_rate_hz + time_offset_s) * (speed + 1.0) + 200.0
    nodes, lanes = plan_route(town, route, session, length, seed=0 if seed is None else seed)
    path = build_path(town, nodes, lanes)
    poses, times = drive_poses(town, path, n, model.scan_rate_hz, model.mount_height, cruise=speed,
                               seed=session if seed is None else seed, time_offset_s=time_offset_s)
    return poses[::stride], times[::stride]


def simulate_drive(town: Town, sensor: str = "nuscenes", frames: int = 100, session: int = 0, seed: int | None = None,
                   route: str = "loop", *, speed: float = 9.5, stride: int = 1, traffic: bool = True,
                   motion_distortion: bool = False, odom_drift: OdomDrift | tuple[float, float] | None = OdomDrift(),
                   mount_height: float | None = None, progress: object | None = None) -> list[SimFrame]:
    """Drive ``frames`` scans of ``sensor`` (``nuscenes`` 20 Hz, ``kitti`` or a datasheet LiDAR 10 Hz) through ``town``.

    ``session`` picks the day (scene changes, direction and start of the route); ``seed`` the
    noise and speed variation (default: derived from the town seed and session), so the same
    arguments give the same bytes. ``route`` is ``loop`` (compact, revisits in both directions
    and with a lane offset) or ``tour`` (random walk). ``stride`` > 1 keeps only every n-th
    scan of the sensor stream (keyframes: a long drive for the price of a short one; stamps
    stay real). ``traffic`` adds moving cars on the streets (transient: not part of the
    session's scene). ``motion_distortion`` fires each column from where the sensor is at
    that moment of the sweep and leaves the points uncompensated, as a raw driver does (off by
    default: then every point is exact in the frame of ``pose``). ``mount_height``: the
    LiDAR's height above the road in metres (default: the preset's, 1.84 m nuScenes, 1.73 m
    KITTI, 1.8 m a datasheet LiDAR on a car roof; 0.4-0.8 m is a small ground robot).
    ``progress(n)`` is called per frame.
    """
    model = lidar_model(sensor, mount_height)
    poses, times = drive(town, sensor, frames, session, seed, route, speed, stride, mount_height=mount_height)
    ends = None
    if motion_distortion:
        ends, _ = drive(town, sensor, frames, session, seed, route, speed, stride,
                        time_offset_s=1.0 / model.scan_rate_hz, mount_height=mount_height)
    odom = drift_odometry(poses, times, OdomDrift.coerce(odom_drift))
    scene = town.scene(session)
    noise_seed = [town.seed, 707, session] if seed is None else [town.seed, 707, session, seed]
    t0 = EPOCH_NS + session * SESSION_GAP_NS
    out = []
    for k in range(frames):
        rng = np.random.default_rng(noise_seed + [k])
        moving = town.traffic(session, float(times[k]), poses[k][:2, 3]) if traffic else None
        sc = scan(town, scene, model, poses[k], rng, moving, None if ends is None else ends[k])
        out.append(SimFrame(
            index=k, stamp_ns=t0 + int(round(times[k] * 1e9)), xyz=sc.xyz, intensity=sc.intensity,
            pose=poses[k], odom_pose=odom[k], session=session, sensor=sensor,
            ring=sc.ring, time=sc.time, kind=sc.kind, motion_distortion=motion_distortion,
        ))
        if progress is not None:
            progress(1)  # type: ignore[operator]
    return out
