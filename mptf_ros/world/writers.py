"""Writers for simulated drives,: KITTI odometry folders and rosbag2 (MCAP).

KITTI: ``velodyne/NNNNNN.bin`` (float32 x, y, z, intensity in the preset's raw units),
``poses.txt`` (LiDAR poses in the town frame, z up, 3x4 row major), ``times.txt`` (seconds
since the first frame), ``calib.txt`` (``Tr`` identity, so the poses are already LiDAR poses),
``sensor.yaml`` (``preset`` and the ``SensorConfig`` fields).
rosbag2: ``/points`` (PointCloud2 in the layout of the preset's ROS driver: nuScenes x y z
intensity ring as float32; Velodyne XYZIRT for kitti and the Velodyne presets; Hesai XYZIRT
with a float64 timestamp; the ouster-ros ``original`` layout for the Ouster presets, organized
beams x columns with NaN for no return; with motion distortion the per-point time fields carry
each point's firing time, and the nuScenes layout gains a float32 ``time``; without it they are
0 since the stamp: the points are exact at the stamp), ``/odom`` (nav_msgs/Odometry with drift) and
``/ground_truth`` (exact), all stamped with the scan time.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.poses import quat_from_matrix
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.world.simulate import SimFrame
from mptf_ros.world.town import WorldError
from mptf_ros.world.trajectory import OdomDrift, drift_odometry

__all__ = ["write_kitti", "write_rosbag", "read_sensor_yaml", "read_kitti_poses", "POINTS_TOPIC", "ODOM_TOPIC",
           "GT_TOPIC"]

POINTS_TOPIC = "/points"
ODOM_TOPIC = "/odom"
GT_TOPIC = "/ground_truth"
LIDAR_FRAME = "lidar"

_IDENTITY_3X4 = "1 0 0 0 0 1 0 0 0 0 1 0"


def _cfg(sensor_cfg: SensorConfig | str) -> SensorConfig:
    if isinstance(sensor_cfg, SensorConfig):
        return sensor_cfg
    if isinstance(sensor_cfg, str):
        return SensorConfig.preset(sensor_cfg)
    raise WorldError(f"sensor_cfg must be a SensorConfig or a preset name, got {type(sensor_cfg).__name__}")


def _check(frames: list[SimFrame]) -> None:
    if not frames:
        raise WorldError("no frames to write")
    stamps = [f.stamp_ns for f in frames]
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise WorldError("frame stamps must increase strictly")


def _pose_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(T, dtype=np.float64)[:3, :4].ravel())


def write_sensor_yaml(path: Path, cfg: SensorConfig) -> None:
    import yaml

    data: dict[str, Any] = {"preset": cfg.name}
    data.update(cfg.to_dict())
    path.write_text(yaml.safe_dump(data, sort_keys=False))


def read_sensor_yaml(path: str | Path) -> SensorConfig:
    """The ``SensorConfig`` of a session's ``sensor.yaml`` (the folder or the file):
    :func:`mptf_ros.sensors.sensor_config.read_sensor_yaml`, failing with a ``WorldError``."""
    from mptf_ros.sensors.sensor_config import read_sensor_yaml as read

    try:
        return read(path)
    except ValueError as err:
        raise WorldError(str(err)) from err


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """``poses.txt`` (12 numbers a line) as (F, 4, 4)."""
    rows = np.loadtxt(path, ndmin=2)
    if rows.shape[1] != 12:
        raise WorldError(f"{path}: expected 12 numbers a line, got {rows.shape[1]}")
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :4] = rows.reshape(-1, 3, 4)
    return out


def write_kitti(out_dir: str | Path, frames: list[SimFrame], sensor_cfg: SensorConfig | str) -> Path:
    """Write one session as a KITTI odometry folder at ``out_dir``; returns it."""
    cfg = _cfg(sensor_cfg)
    _check(frames)
    out = Path(out_dir)
    velo = out / "velodyne"
    velo.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(frames):
        rec = np.empty((len(f.xyz), 4), dtype="<f4")
        rec[:, :3] = f.xyz
        rec[:, 3] = f.intensity
        rec.tofile(velo / f"{k:06d}.bin")
    (out / "poses.txt").write_text("".join(_pose_line(f.pose) + "\n" for f in frames))
    t0 = frames[0].stamp_ns
    (out / "times.txt").write_text("".join(f"{(f.stamp_ns - t0) * 1e-9:.6e}\n" for f in frames))
    (out / "calib.txt").write_text("".join(f"P{i}: {_IDENTITY_3X4}\n" for i in range(4)) + f"Tr: {_IDENTITY_3X4}\n")
    write_sensor_yaml(out / "sensor.yaml", cfg)
    return out


_VELODYNE_DT = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                         "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                         "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
_HESAI_DT = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "timestamp"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f8"],
                      "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 26})
_OUSTER_DT = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                       "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
                       "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})
_POINTFIELD_TYPES = {"f4": 7, "f8": 8, "u2": 4, "u4": 6}


def _layout(cfg: SensorConfig) -> str:
    from mptf_ros.sensors.lidar_specs import LIDAR_SPECS

    if cfg.name == "nuscenes":
        return "nuscenes"
    spec = LIDAR_SPECS.get(cfg.name)
    return spec.layout if spec is not None else "velodyne"


def _cloud_fields(cfg: SensorConfig, f: SimFrame) -> tuple[list[tuple[str, int, int]], int, np.ndarray, int, int]:
    """(fields, point_step, data, height, width) of the preset's driver layout for one scan."""
    n = len(f.xyz)
    ring = f.ring if f.ring is not None else np.zeros(n, np.uint16)
    firing = f.time if f.time is not None else np.zeros(n, np.float32)
    # Raw sweeps carry each point's firing time (s since the stamp) so odometry can deskew them;
    # a compensated sweep's points are all exact at the stamp: time 0.
    time = firing if f.motion_distortion else np.zeros(n, np.float32)
    layout = _layout(cfg)
    height, width = 1, n
    if layout == "nuscenes":
        names = ["x", "y", "z", "intensity", "ring"] + (["time"] if f.motion_distortion else [])
        rec = np.empty(n, np.dtype([(name, "<f4") for name in names]))
        rec["ring"] = ring
        if f.motion_distortion:
            rec["time"] = time
    elif layout == "ouster":
        # organized as ouster-ros publishes it: one row per beam (0 = top), one column per firing,
        # NaN where a beam had no return; `intensity` is the signal (photon counts, falling with
        # range), `reflectivity` the calibrated 0..255 value the scan carries
        from mptf_ros.world.sensor import LidarModel

        model = LidarModel.preset(cfg.name)
        height, width = model.beams, model.azimuth_steps
        col = np.rint(firing.astype(np.float64) * model.azimuth_steps * model.scan_rate_hz).astype(np.int64)
        rec = np.zeros(height * width, _OUSTER_DT)
        rec["x"] = rec["y"] = rec["z"] = rec["intensity"] = np.nan
        slot = ring.astype(np.int64) * width + col
        r = np.linalg.norm(f.xyz.astype(np.float64), axis=1)
        rec["t"][slot] = np.rint(time.astype(np.float64) * 1e9).astype(np.uint32)
        rec["reflectivity"][slot] = np.clip(np.rint(f.intensity), 0, 255).astype(np.uint16)
        rec["ring"] = np.repeat(np.arange(height, dtype=np.uint16), width)
        rec["range"][slot] = np.rint(r * 1000.0).astype(np.uint32)
        rec["x"][slot], rec["y"][slot], rec["z"][slot] = f.xyz[:, 0], f.xyz[:, 1], f.xyz[:, 2]
        rec["intensity"][slot] = np.minimum(np.rint(f.intensity * (1.0 + 400.0 / np.maximum(r, 0.5) ** 2)), 65535.0)
        return _fields_of(_OUSTER_DT), _OUSTER_DT.itemsize, np.frombuffer(rec.tobytes(), np.uint8), height, width
    elif layout == "hesai":
        rec = np.empty(n, _HESAI_DT)
        rec["ring"] = ring  # Hesai numbers channels from the top beam, as the scan does
        rec["timestamp"] = f.stamp_s + time.astype(np.float64)
    else:
        rec = np.empty(n, _VELODYNE_DT)
        beams = max(cfg.height, int(ring.max()) + 1 if n else 0)
        rec["ring"] = beams - 1 - ring.astype(np.int64)  # the Velodyne driver's ring 0 is the lowest beam
        rec["time"] = time
    rec["x"], rec["y"], rec["z"] = f.xyz[:, 0], f.xyz[:, 1], f.xyz[:, 2]
    rec["intensity"] = f.intensity
    return _fields_of(rec.dtype), rec.dtype.itemsize, np.frombuffer(rec.tobytes(), dtype=np.uint8), height, width


def _fields_of(dt: np.dtype) -> list[tuple[str, int, int]]:
    return [(name, int(dt.fields[name][1]), _POINTFIELD_TYPES[dt.fields[name][0].str[1:]]) for name in dt.names]


def write_rosbag(out_dir: str | Path, frames: list[SimFrame], sensor_cfg: SensorConfig | str,
                 odom_drift: OdomDrift | tuple[float, float] | None = None) -> Path:
    """Write one session as a rosbag2 folder (MCAP) at ``out_dir`` (must not exist, or be empty).

    ``odom_drift`` None keeps each frame's ``odom_pose``; otherwise /odom is recomputed from the
    ground truth with that drift (deterministic).
    """
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.writer import StoragePlugin
    from rosbags.typesys import Stores, get_typestore

    cfg = _cfg(sensor_cfg)
    _check(frames)
    out = Path(out_dir)
    if out.exists():
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        else:
            raise WorldError(f"rosbag output {out} already exists and is not empty")
    out.parent.mkdir(parents=True, exist_ok=True)
    poses = np.stack([f.pose for f in frames])
    stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
    if odom_drift is None:
        odom = np.stack([f.odom_pose for f in frames])
    else:
        odom = drift_odometry(poses, (stamps - stamps[0]) * 1e-9, OdomDrift.coerce(odom_drift))

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    PointField, PointCloud2 = T["sensor_msgs/msg/PointField"], T["sensor_msgs/msg/PointCloud2"]
    Odometry = T["nav_msgs/msg/Odometry"]
    PoseWC, Pose = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/Pose"]
    TwistWC, Twist = T["geometry_msgs/msg/TwistWithCovariance"], T["geometry_msgs/msg/Twist"]
    Point, Quat, Vec3 = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]

    def header(stamp: int, frame: str) -> Any:
        return Header(stamp=Time(sec=int(stamp // 1_000_000_000), nanosec=int(stamp % 1_000_000_000)), frame_id=frame)

    def odom_msg(k: int, P: np.ndarray, frame: str, cov: float) -> Any:
        qx, qy, qz, qw = quat_from_matrix(P[k, :3, :3])
        j = max(k - 1, 0) if k > 0 else min(1, len(P) - 1)
        dt = abs(stamps[k] - stamps[j]) * 1e-9
        if dt > 0:
            inc = np.linalg.inv(P[min(j, k)]) @ P[max(j, k)]
            lin = inc[:3, 3] / dt
            ang = np.array([0.0, 0.0, np.arctan2(inc[1, 0], inc[0, 0]) / dt])
        else:
            lin = ang = np.zeros(3)
        pcov = np.zeros(36)
        pcov[::7] = cov
        return Odometry(
            header=header(int(stamps[k]), frame), child_frame_id=LIDAR_FRAME,
            pose=PoseWC(pose=Pose(position=Point(x=float(P[k, 0, 3]), y=float(P[k, 1, 3]), z=float(P[k, 2, 3])),
                                  orientation=Quat(x=qx, y=qy, z=qz, w=qw)), covariance=pcov),
            twist=TwistWC(twist=Twist(linear=Vec3(x=float(lin[0]), y=float(lin[1]), z=float(lin[2])),
                                      angular=Vec3(x=float(ang[0]), y=float(ang[1]), z=float(ang[2]))),
                          covariance=pcov.copy()),
        )

    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c_pts = writer.add_connection(POINTS_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=ts)
        c_odom = writer.add_connection(ODOM_TOPIC, "nav_msgs/msg/Odometry", typestore=ts)
        c_gt = writer.add_connection(GT_TOPIC, "nav_msgs/msg/Odometry", typestore=ts)
        for k, f in enumerate(frames):
            fields, step, data, height, width = _cloud_fields(cfg, f)
            msg = PointCloud2(
                header=header(f.stamp_ns, LIDAR_FRAME), height=height, width=width,
                fields=[PointField(name=nm, offset=off, datatype=dt, count=1) for nm, off, dt in fields],
                is_bigendian=False, point_step=step, row_step=step * width, data=data, is_dense=height == 1,
            )
            writer.write(c_pts, f.stamp_ns, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
            writer.write(c_odom, f.stamp_ns, ts.serialize_cdr(odom_msg(k, odom, "odom", 0.01), "nav_msgs/msg/Odometry"))
            writer.write(c_gt, f.stamp_ns, ts.serialize_cdr(odom_msg(k, poses, "map", 0.0), "nav_msgs/msg/Odometry"))
    write_sensor_yaml(out / "sensor.yaml", cfg)
    return out


def clear_dir(path: Path) -> None:
    """Remove ``path`` when it exists (used by the CLI's --overwrite)."""
    if path.exists():
        shutil.rmtree(path)
