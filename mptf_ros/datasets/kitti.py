"""KITTI odometry: Velodyne scans, ground-truth poses and the KITTI 00 protocol.

Two layouts are read:

- the benchmark layout ``ROOT/sequences/NN/{velodyne/*.bin, calib.txt, times.txt}`` with the
  poses in ``ROOT/poses/NN.txt`` (or ``ROOT/sequences/NN/poses.txt``);
- a flat folder ``ROOT/{velodyne/, poses.txt, calib.txt[, times.txt]}`` (``../shared/data/kitti00``,
  or a sequence folder whose poses sit in ``../../poses/NN.txt``).

The poses are of camera 0; the LiDAR pose of frame i is ``inv(Tr) @ P_i @ Tr`` (``Tr`` the
Velodyne-to-camera calibration), which is z up. Only frames with a scan file are kept (a folder
with a few scans is a valid, short sequence); their KITTI frame numbers are kept in
``meta["frame_ids"]`` and are what the causal gap counts. Without ``times.txt`` the stamps are
``frame / scan_rate_hz``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mptf_ros.datasets.base import DatasetError, EvalSplit, Sequence
from mptf_ros.datasets.scanfiles import ScanFiles
from mptf_ros.datasets.splits import causal_split
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["read_poses_txt", "read_calib_tr", "kitti_lidar_poses", "load_kitti_sequence", "kitti_protocol"]


def read_poses_txt(path: str | Path) -> np.ndarray:
    """(F, 4, 4) float64 poses of a KITTI poses file (12 numbers a line, row-major 3x4)."""
    path = Path(path)
    try:
        raw = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot read KITTI poses {path}: {err}") from err
    if raw.size == 0:
        raise DatasetError(f"{path}: no poses")
    if raw.shape[1] != 12:
        raise DatasetError(f"{path}: expected 12 numbers a line, got {raw.shape[1]}")
    poses = np.tile(np.eye(4), (raw.shape[0], 1, 1))
    poses[:, :3, :4] = raw.reshape(-1, 3, 4)
    return poses


def read_calib_tr(path: str | Path) -> np.ndarray:
    """The 4x4 ``Tr`` (Velodyne -> camera 0) of a KITTI ``calib.txt``."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise DatasetError(f"cannot read KITTI calibration {path} (the LiDAR poses need its Tr): {err}") from err
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                vals = np.array(rest.split(), dtype=np.float64)
            except ValueError as err:
                raise DatasetError(f"{path}: Tr is not numeric: {err}") from err
            if vals.size != 12:
                raise DatasetError(f"{path}: Tr must have 12 numbers, got {vals.size}")
            tr = np.eye(4)
            tr[:3, :4] = vals.reshape(3, 4)
            return tr
    raise DatasetError(f"{path}: no 'Tr:' line")


def kitti_lidar_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """LiDAR poses ``inv(Tr) @ P_i @ Tr`` from camera-0 poses ``P_i`` (F, 4, 4)."""
    tr = np.asarray(tr, dtype=np.float64)
    return np.linalg.inv(tr)[None] @ np.asarray(camera_poses, dtype=np.float64) @ tr[None]


def _resolve(root: Path, seq: str) -> tuple[Path, Path]:
    """(sequence folder holding velodyne/, poses file) for either layout."""
    bench = root / "sequences" / seq
    if bench.is_dir():
        for poses in (root / "poses" / f"{seq}.txt", bench / "poses.txt"):
            if poses.exists():
                return bench, poses
        raise DatasetError(f"{root}: no poses for sequence {seq} ({root / 'poses' / f'{seq}.txt'} is missing)")
    if (root / "velodyne").is_dir():
        for poses in (root / "poses.txt", root.parent.parent / "poses" / f"{root.name}.txt"):
            if poses.exists():
                return root, poses
        raise DatasetError(f"{root}: no poses.txt")
    raise DatasetError(f"{root}: neither a KITTI root (sequences/{seq}/velodyne) nor a folder with velodyne/")


def load_kitti_sequence(root: str | Path, seq: str = "00", sensor: SensorConfig | None = None) -> Sequence:
    """One KITTI odometry sequence as a :class:`Sequence` of LiDAR poses (z up), scans read
    lazily. ``seq`` is the two-digit sequence in the benchmark layout (ignored for a flat
    folder); ``sensor`` defaults to :meth:`SensorConfig.kitti`."""
    root = Path(root)
    seq = f"{int(seq):02d}" if str(seq).isdigit() else str(seq)
    folder, poses_path = _resolve(root, seq)
    cam_poses = read_poses_txt(poses_path)
    tr = read_calib_tr(folder / "calib.txt")
    sensor = sensor or SensorConfig.kitti()
    n_poses = cam_poses.shape[0]

    scans: dict[int, Path] = {}
    for p in (folder / "velodyne").glob("*.bin"):
        if p.stem.isdigit():
            scans[int(p.stem)] = p
    if not scans:
        raise DatasetError(f"{folder / 'velodyne'}: no NNNNNN.bin scans")
    ids = np.array(sorted(scans), dtype=np.int64)
    if ids[-1] >= n_poses:
        raise DatasetError(f"{scans[int(ids[-1])]} has no pose: {poses_path} has {n_poses} lines")

    times_path = folder / "times.txt"
    if times_path.exists():
        try:
            all_times = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
        except ValueError as err:
            raise DatasetError(f"cannot read {times_path}: {err}") from err
        if all_times.shape != (n_poses,):
            raise DatasetError(f"{times_path}: {all_times.size} stamps for {n_poses} poses")
        stamps = all_times[ids]
    else:
        stamps = ids / sensor.scan_rate_hz
    poses = kitti_lidar_poses(cam_poses[ids], tr)
    paths = [scans[int(i)] for i in ids]

    load = ScanFiles(paths, "kitti", np.round(stamps * 1e9).astype(np.int64))
    bench = folder.name == seq and folder.parent.name == "sequences"
    name = f"kitti-{seq}" if bench else folder.name
    meta = {"root": str(root), "folder": str(folder), "sequence": seq if bench else folder.name, "frame_ids": ids, "tr": tr}
    return Sequence(name=name, sensor=sensor, poses=poses, stamps_s=stamps, load=load, meta=meta)


def kitti_protocol(seq: Sequence, gap_frames: int = 100, positive_radius: float = 9.0) -> EvalSplit:
    """The KITTI 00 protocol of OverlapTransformer: every frame is a query once it has a
    database, and the database of a query is the frames more than ``gap_frames`` frames older
    (frame j with ``j < i - gap_frames``, counted in KITTI frame numbers). The top-1 is scored
    against the positives within ``positive_radius``; the precision-recall curve sweeps the top-1
    descriptor distance, so queries without a revisit stay in (they are the true negatives)."""
    return causal_split(seq, gap_frames, positive_radius, name=f"kitti:{seq.name}:causal{gap_frames}")
