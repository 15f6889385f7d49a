"""NCLT (University of Michigan North Campus Long-Term): sessions of Velodyne scans with
ground-truth poses, and the database-session / query-session protocol.

Layout of one session (``ROOT/<date>/`` as the NCLT archives unpack, or the session folder
itself): ``velodyne_sync/<utime>.bin`` (read with ``load_scan(path, "nclt")``, used as stored,
the scan formats) and the ground truth ``groundtruth_<date>.csv`` (no header; utime [us], x, y, z, roll,
pitch, yaw [m, rad]), found in the session folder, in ``ROOT/`` or in ``ROOT/ground_truth/``.

Frames we assume and the transform applied to the poses (the scans are never changed):

- NCLT's ground truth is the body pose in a local NED-like frame (x north, y east, z down) with
  the body x forward, y right, z down, and ``R = Rz(yaw) Ry(pitch) Rx(roll)``. Both frames are
  turned z up with ``F = diag(1, -1, -1)``: ``T_zup = F @ T_ned @ F`` (x north, y west, z up;
  body x forward, y left, z up).
- The LiDAR pose is ``T_zup @ lidar_extrinsic``. The default extrinsic is NCLT's Velodyne lever
  arm in that body frame (x 0.002, y 0.004, z 0.957 m) and no rotation: the scans are used as
  stored (ground below), not mirrored into NCLT's z-down Velodyne frame, so NCLT's Velodyne
  rotation (roll 0.8, pitch 0.2, yaw -90.7 deg) does not describe their axes. Pass another 4x4
  extrinsic when the scan's yaw relative to the body matters (it does not for place recognition
  by position).
- Poses are interpolated to each scan's utime (linear position, slerp rotation); scans outside
  the ground truth, or between two ground-truth samples more than ``max_gap_s`` apart, are
  dropped (counted in ``meta["dropped_scans"]``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mptf_ros.datasets.base import DatasetError, EvalSplit, Sequence
from mptf_ros.datasets.scanfiles import ScanFiles
from mptf_ros.datasets.splits import session_split
from mptf_ros.poses import interpolate_poses
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "NED_TO_ZUP",
    "NCLT_LIDAR_EXTRINSIC",
    "read_nclt_groundtruth",
    "nclt_body_poses",
    "interpolate_poses",
    "load_nclt_session",
    "nclt_sessions",
    "nclt_protocol",
]

#: ``F``: NED-like (x, y, z down) to z up (x, -y, -z); its own inverse.
NED_TO_ZUP = np.diag([1.0, -1.0, -1.0, 1.0])
#: Default LiDAR-in-body transform (z-up body frame): NCLT's Velodyne lever arm, no rotation.
NCLT_LIDAR_EXTRINSIC = np.array(
    [[1.0, 0.0, 0.0, 0.002], [0.0, 1.0, 0.0, 0.004], [0.0, 0.0, 1.0, 0.957], [0.0, 0.0, 0.0, 1.0]]
)


def read_nclt_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(utime (N,) int64, xyzrpy (N, 6) float64) of a ``groundtruth_<date>.csv``, sorted by
    time; rows with non-finite values (NCLT's first row is NaN) are dropped."""
    path = Path(path)
    try:
        raw = np.loadtxt(path, delimiter=",", dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot read NCLT ground truth {path}: {err}") from err
    if raw.shape[1] != 7:
        raise DatasetError(f"{path}: expected 7 columns (utime, x, y, z, roll, pitch, yaw), got {raw.shape[1]}")
    raw = raw[np.isfinite(raw).all(axis=1)]
    if len(raw) < 2:
        raise DatasetError(f"{path}: fewer than two valid ground-truth rows")
    raw = raw[np.argsort(raw[:, 0], kind="stable")]
    raw = raw[np.concatenate([[True], np.diff(raw[:, 0]) > 0])]  # one row per utime
    return raw[:, 0].astype(np.int64), raw[:, 1:]


def nclt_body_poses(xyzrpy: np.ndarray) -> np.ndarray:
    """(N, 4, 4) z-up body poses ``F @ T_ned @ F`` from NCLT (x, y, z, roll, pitch, yaw)."""
    from scipy.spatial.transform import Rotation

    xyzrpy = np.asarray(xyzrpy, dtype=np.float64).reshape(-1, 6)
    t = np.tile(np.eye(4), (len(xyzrpy), 1, 1))
    # Rz(yaw) Ry(pitch) Rx(roll): intrinsic z-y-x Euler angles.
    t[:, :3, :3] = Rotation.from_euler("ZYX", xyzrpy[:, [5, 4, 3]]).as_matrix()
    t[:, :3, 3] = xyzrpy[:, :3]
    return NED_TO_ZUP[None] @ t @ NED_TO_ZUP[None]


def _session_folder(root: Path, session: str | None) -> Path:
    folder = root / session if session else root
    if not (folder / "velodyne_sync").is_dir():
        raise DatasetError(f"{folder}: no velodyne_sync/ folder (NCLT layout: ROOT/<date>/velodyne_sync/<utime>.bin)")
    return folder


def _groundtruth_path(root: Path, folder: Path, date: str) -> Path:
    name = f"groundtruth_{date}.csv"
    for cand in (folder / name, root / name, root / "ground_truth" / name, folder.parent / name):
        if cand.exists():
            return cand
    found = sorted(p.name for p in folder.glob("groundtruth_*.csv"))
    if len(found) == 1:
        return folder / found[0]
    raise DatasetError(f"no {name} in {folder}, {root} or {root / 'ground_truth'}")


def load_nclt_session(
    root: str | Path,
    session: str | None = None,
    lidar_extrinsic: np.ndarray | None = None,
    max_gap_s: float = 1.0,
    sensor: SensorConfig | None = None,
) -> Sequence:
    """One NCLT session (``ROOT/<session>/``, or ``ROOT`` itself when ``session`` is None) as
    a :class:`Sequence` of z-up LiDAR poses interpolated to the scan stamps."""
    root = Path(root)
    folder = _session_folder(root, session)
    date = session or folder.name
    scans: dict[int, Path] = {}
    for p in (folder / "velodyne_sync").glob("*.bin"):
        if p.stem.isdigit():
            scans[int(p.stem)] = p
    if not scans:
        raise DatasetError(f"{folder / 'velodyne_sync'}: no <utime>.bin scans")
    utimes = np.array(sorted(scans), dtype=np.int64)
    gt_t, gt = read_nclt_groundtruth(_groundtruth_path(root, folder, date))
    extrinsic = NCLT_LIDAR_EXTRINSIC if lidar_extrinsic is None else np.asarray(lidar_extrinsic, dtype=np.float64)
    if extrinsic.shape != (4, 4):
        raise ValueError(f"lidar_extrinsic must be 4x4, got {extrinsic.shape}")
    body, valid = interpolate_poses(gt_t * 1e-6, nclt_body_poses(gt), utimes * 1e-6, max_gap_s)
    if not valid.any():
        raise DatasetError(f"{folder}: no scan lies within the ground truth's time span")
    kept = utimes[valid]
    paths = [scans[int(u)] for u in kept]

    load = ScanFiles(paths, "nclt", kept * 1000)
    meta = {
        "root": str(root),
        "folder": str(folder),
        "session": date,
        "utimes": kept,
        "dropped_scans": int((~valid).sum()),
        "lidar_extrinsic": extrinsic,
    }
    return Sequence(
        name=f"nclt-{date}",
        sensor=sensor or SensorConfig.nclt(),
        poses=body @ extrinsic[None],
        stamps_s=kept * 1e-6,
        load=load,
        meta=meta,
    )


def nclt_sessions(root: str | Path) -> list[str]:
    """Session names (sorted) under an NCLT root: the folders holding ``velodyne_sync/``."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"NCLT root {root} is not a folder")
    return sorted(p.name for p in root.iterdir() if (p / "velodyne_sync").is_dir())


def nclt_protocol(
    db_session: Sequence,
    query_session: Sequence,
    positive_radius: float = 9.0,
    db_spacing: float | None = None,
    query_spacing: float | None = None,
    drop_unmatched: bool = True,
) -> EvalSplit:
    """Database session against a query session (:func:`~mptf_ros.datasets.splits.session_split`):
    the database is the whole first session (or a greedy ``db_spacing`` subset), the queries
    the second session's frames (or a greedy ``query_spacing`` subset), without those farther
    than ``positive_radius`` from every database frame when ``drop_unmatched``."""
    db_name = db_session.meta.get("session", db_session.name)
    q_name = query_session.meta.get("session", query_session.name)
    return session_split(
        db_session,
        query_session,
        positive_radius=positive_radius,
        db_spacing=db_spacing,
        query_spacing=query_spacing,
        drop_unmatched=drop_unmatched,
        name=f"nclt:{db_name}->{q_name}",
    )
