"""The synthetic world as written by ``mptf simulate --format kitti``.

Layout: ``ROOT/session_<k>/velodyne/NNNNNN.bin`` (float32 x, y, z, intensity in the preset's
raw units), ``poses.txt`` (LiDAR poses in the town frame, 12 numbers a line), ``times.txt``,
``calib.txt`` (``Tr``) and ``sensor.yaml`` (the preset name and its fields).

The protocol: session 0 (the lowest session number) is the database, every other session is a
query session; a top-1 is correct within 9 m; queries with no database frame within 9 m are
left out. The sessions of a town may come from different sensors and mount heights.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mptf_ros.datasets.base import DatasetError, EvalSplit, Sequence
from mptf_ros.datasets.kitti import kitti_lidar_poses, read_calib_tr, read_poses_txt
from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.sensors.sensor_config import read_sensor_yaml as _read_sensor_yaml

__all__ = [
    "read_sensor_yaml",
    "read_session",
    "read_synthetic",
    "synthetic_splits",
    "session_dirs",
    "town_dirs",
]

_SESSION_RE = re.compile(r"^session_(\d+)$")


def read_sensor_yaml(path: Path) -> SensorConfig:
    """:func:`mptf_ros.sensors.sensor_config.read_sensor_yaml`, failing with a ``DatasetError``."""
    try:
        return _read_sensor_yaml(path)
    except ValueError as err:
        raise DatasetError(str(err)) from err


def session_dirs(root: Path) -> list[Path]:
    """``ROOT/session_<k>`` folders sorted by k."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"synthetic root {root} is not a folder")
    found = []
    for child in root.iterdir():
        m = _SESSION_RE.match(child.name)
        if m and child.is_dir():
            found.append((int(m.group(1)), child))
    if not found:
        raise DatasetError(f"{root}: no session_<k> folders (write one with `mptf simulate --format kitti`)")
    return [p for _, p in sorted(found)]


def town_dirs(root: Path) -> list[Path]:
    """``[root]`` when it holds session_<k>/ folders, else its child folders that do (sorted)."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"synthetic root {root} is not a folder")

    def has_sessions(p: Path) -> bool:
        return any(_SESSION_RE.match(c.name) and c.is_dir() for c in p.iterdir())

    if has_sessions(root):
        return [root]
    towns = sorted(c for c in root.iterdir() if c.is_dir() and has_sessions(c))
    if not towns:
        raise DatasetError(f"{root}: no session_<k> folders (write them with `mptf simulate --format kitti`)")
    return towns


def read_session(folder: Path, name: str | None = None) -> Sequence:
    """One session folder as a :class:`Sequence` (scans read lazily from ``velodyne/``)."""
    folder = Path(folder)
    velo = folder / "velodyne"
    if not velo.is_dir():
        raise DatasetError(f"{folder}: missing velodyne/ folder")
    scans = sorted(velo.glob("*.bin"))
    sensor_path = folder / "sensor.yaml"
    if not sensor_path.exists():
        sensor_path = folder.parent / "sensor.yaml"
    if not sensor_path.exists():
        raise DatasetError(f"{folder}: missing sensor.yaml")
    sensor = read_sensor_yaml(sensor_path)
    poses = read_poses_txt(folder / "poses.txt")
    calib = folder / "calib.txt"
    if calib.exists():  # KITTI convention: camera poses; the LiDAR pose is Tr^-1 P Tr (Tr = I here)
        poses = kitti_lidar_poses(poses, read_calib_tr(calib))
    times_path = folder / "times.txt"
    try:
        stamps = np.loadtxt(times_path, dtype=np.float64, ndmin=1) if times_path.exists() else None
    except ValueError as err:
        raise DatasetError(f"cannot read {times_path}: {err}") from err
    if stamps is None:
        stamps = np.arange(len(poses)) / sensor.scan_rate_hz
    if not (len(scans) == len(poses) == len(stamps)):
        raise DatasetError(
            f"{folder}: {len(scans)} scans, {len(poses)} poses and {len(stamps)} stamps must agree"
        )
    stamps_ns = np.round(stamps * 1e9).astype(np.int64)

    def load(i: int) -> Cloud:
        raw = np.fromfile(scans[i], dtype=np.float32)
        if raw.size % 4:
            raise DatasetError(f"{scans[i]}: size is not a multiple of 4 float32")
        pts = raw.reshape(-1, 4)
        keep = np.isfinite(pts).all(axis=1)
        pts = pts[keep]
        return Cloud(
            xyz=np.ascontiguousarray(pts[:, :3]),
            intensity=np.ascontiguousarray(pts[:, 3]),
            stamp_ns=int(stamps_ns[i]),
            frame_id="lidar",
        )

    m = _SESSION_RE.match(folder.name)
    meta = {"root": str(folder.parent), "session": int(m.group(1)) if m else None, "folder": str(folder)}
    return Sequence(
        name=name or f"{folder.parent.name}/{folder.name}",
        sensor=sensor,
        poses=poses,
        stamps_s=stamps,
        load=load,
        meta=meta,
    )


def read_synthetic(root: Path) -> list[Sequence]:
    """Every session of a ``mptf simulate --format kitti`` output, session 0 first. Sessions
    may come from different sensors (``mptf simulate --first-session``): each keeps its own
    ``sensor.yaml``, and a model sees them all through its own grid."""
    return [read_session(d) for d in session_dirs(root)]


def synthetic_splits(root: Path | list[Sequence], positive_radius: float = 9.0) -> list[EvalSplit]:
    """The synthetic protocol: one :class:`EvalSplit` per query session k >= 1, each against the
    whole of session 0; queries without a database frame within ``positive_radius`` are left
    out. A folder of towns (each with its session_<k>/ folders) gives the splits of
    every town, so one run scores several held-out towns."""
    if not isinstance(root, list):
        towns = town_dirs(Path(root))
        if towns != [Path(root)]:
            return [split for t in towns for split in synthetic_splits(t, positive_radius)]
    seqs = read_synthetic(Path(root)) if not isinstance(root, list) else root
    if len(seqs) < 2:
        raise DatasetError("the synthetic protocol needs at least two sessions (session 0 is the database)")
    from mptf_ros.datasets.splits import session_split

    db = seqs[0]
    return [session_split(db, q, positive_radius, drop_unmatched=True, name=f"synthetic:{q.name}") for q in seqs[1:]]
