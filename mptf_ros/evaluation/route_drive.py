"""The in-session loop-closure protocol of one drive (``mptf evaluate --route-drive``).

Every frame of a drive queries its own past at least ``min_gap_s`` (30 s) older, as a SLAM
front end does (the recognizer's ``exclude_recent_s``). A system reports at most one closure per query frame: ``(query frame, match
frame)``. With the ground-truth LiDAR poses:

- a closure is *true at R* when the two positions lie within R metres (horizontal);
- a frame *has a revisit at R* when an earlier frame at least ``min_gap_s`` older lies within
  R metres; recall at R = frames with a true closure / frames with a revisit;
- precision at R = true closures / closures;
- each revisit frame falls in a heading category by the heading difference to its nearest
  earlier frame within R: ``same_heading`` (under 45 deg), ``crossing_heading`` (45 to 135
  deg: a street crossed at an intersection) or ``opposite_heading`` (over 135 deg).

:func:`grade_closures` is the one grading function: MPTF through the recognizer, Scan Context,
and other systems (``bench/mapclosures_compare.py``) are graded by it alike.
:func:`evaluate_route_drive` runs a drive through :class:`~mptf_ros.recognizer.PlaceRecognizer`
built from a :class:`~mptf_ros.config.RecognizerConfig`, the path the node and ``mptf replay``
take, so the figures are what users get.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "HEADING_CATEGORIES",
    "RADII",
    "heading_category",
    "past_revisits",
    "grade_closures",
    "RouteDrive",
    "open_route_drive",
    "RouteDriveResult",
    "evaluate_route_drive",
    "read_closures_csv",
    "write_closures_csv",
    "format_grade",
]

HEADING_CATEGORIES = ("same_heading", "opposite_heading", "crossing_heading")
#: Radii (m) the protocol reports: the paper's 9 m and a stricter 5 m.
RADII = (9.0, 5.0)
MIN_GAP_S = 30.0


def _yaw(poses: np.ndarray) -> np.ndarray:
    return np.arctan2(poses[..., 1, 0], poses[..., 0, 0])


def heading_category(query_pose: np.ndarray, match_pose: np.ndarray) -> str:
    """``same_heading`` (|heading difference| < 45 deg), ``opposite_heading`` (> 135 deg) or
    ``crossing_heading`` (45 to 135 deg) of two 4x4 poses, heading = yaw of the x axis."""
    d = abs(math.degrees(float(np.angle(np.exp(1j * (_yaw(np.asarray(query_pose)) - _yaw(np.asarray(match_pose))))))))
    return "same_heading" if d < 45.0 else "opposite_heading" if d > 135.0 else "crossing_heading"


def _check_drive(poses: np.ndarray, stamps_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    poses = np.asarray(poses, dtype=np.float64)
    stamps_s = np.asarray(stamps_s, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (F, 4, 4), got {poses.shape}")
    if stamps_s.shape != (len(poses),):
        raise ValueError(f"stamps_s must have one stamp per pose ({len(poses)}), got {stamps_s.shape}")
    if len(stamps_s) > 1 and np.any(np.diff(stamps_s) < 0):
        raise ValueError("stamps_s must not decrease (frames in drive order)")
    return poses, stamps_s


def past_revisits(poses: np.ndarray, stamps_s: np.ndarray, radius: float, min_gap_s: float = MIN_GAP_S) -> np.ndarray:
    """For every frame, its nearest earlier frame (horizontal distance) within ``radius`` m that
    is at least ``min_gap_s`` older (the older one of equally near frames), or -1: the frames
    that have a revisit (the queries of :func:`mptf_ros.world.revisit_pairs`)."""
    from scipy.spatial import cKDTree

    poses, stamps_s = _check_drive(poses, stamps_s)
    xy = poses[:, :2, 3]
    nearest = np.full(len(xy), -1, dtype=np.int64)
    if len(xy) < 2:
        return nearest
    pairs = cKDTree(xy).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return nearest
    i, j = np.maximum(pairs[:, 0], pairs[:, 1]), np.minimum(pairs[:, 0], pairs[:, 1])
    ok = stamps_s[i] - stamps_s[j] >= min_gap_s
    i, j = i[ok], j[ok]
    d = np.linalg.norm(xy[i] - xy[j], axis=1)
    order = np.lexsort((j, d, i))  # equally near: the older frame
    i, j = i[order], j[order]
    first = np.r_[True, i[1:] != i[:-1]] if len(i) else np.zeros(0, bool)
    nearest[i[first]] = j[first]
    return nearest


def grade_closures(poses: np.ndarray, stamps_s: np.ndarray, closures: np.ndarray | list[tuple[int, int]],
                   radii: tuple[float, ...] = RADII, min_gap_s: float = MIN_GAP_S) -> dict[str, Any]:
    """Grade one system's closures on one drive (module doc).

    ``closures``: (K, 2) frame indices ``(query, match)`` in the system's order; only the first
    closure of a query frame counts, and closures whose match is less than ``min_gap_s``
    older than the query are left out (counted in ``closures_too_recent``): the protocol only
    asks for the past beyond the gap.
    """
    poses, stamps_s = _check_drive(poses, stamps_s)
    n = len(poses)
    c = np.asarray(closures, dtype=np.int64).reshape(-1, 2)
    if len(c) and (c.min() < 0 or c.max() >= n):
        raise ValueError(f"closure frame indices must lie in 0..{n - 1}")
    _, first = np.unique(c[:, 0], return_index=True)
    c = c[np.sort(first)]
    recent = stamps_s[c[:, 0]] - stamps_s[c[:, 1]] < min_gap_s
    c = c[~recent]
    xy = poses[:, :2, 3]
    dist = np.linalg.norm(xy[c[:, 0]] - xy[c[:, 1]], axis=1)
    out: dict[str, Any] = {
        "frames": n,
        "closures": int(len(c)),
        "closures_too_recent": int(recent.sum()),
        "min_gap_s": float(min_gap_s),
        "closure_error_median_m": float(np.median(dist)) if len(dist) else None,
    }
    for radius in radii:
        nearest = past_revisits(poses, stamps_s, radius, min_gap_s)
        has = nearest >= 0
        true = dist <= radius
        found = np.zeros(n, dtype=bool)
        found[c[true, 0]] = True
        block: dict[str, Any] = {
            "precision": float(true.mean()) if len(c) else None,
            "recall": float(found[has].mean()) if has.any() else None,
            "true_closures": int(true.sum()),
            "false_closures": int((~true).sum()),
            "revisit_frames": int(has.sum()),
            "false_closure_error_median_m": float(np.median(dist[~true])) if (~true).any() else None,
        }
        cats = np.array([heading_category(poses[i], poses[nearest[i]]) if has[i] else "" for i in range(n)])
        block["categories"] = {}
        for cat in HEADING_CATEGORIES:
            m = cats == cat
            block["categories"][cat] = {"revisit_frames": int(m.sum()), "found": int(found[m].sum()),
                                        "recall": float(found[m].mean()) if m.any() else None}
        out[f"{radius:g}m"] = block
    return out


def format_grade(grade: dict[str, Any], name: str = "") -> list[str]:
    """The lines a user reads: per radius precision, recall and the recall per heading."""
    pct = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    lines = []
    for key, block in grade.items():
        if not isinstance(block, dict) or "precision" not in block:
            continue
        cats = " / ".join(f"{pct(block['categories'][c]['recall'])} ({block['categories'][c]['revisit_frames']})"
                          for c in HEADING_CATEGORIES)
        lines.append(f"{name + ': ' if name else ''}at {key}: precision {pct(block['precision'])} "
                     f"({block['true_closures']} true, {block['false_closures']} false), recall {pct(block['recall'])} "
                     f"of {block['revisit_frames']} revisit frames; same / opposite / crossing heading {cats}")
    return lines


# ------------------------------------------------------------------------------ drives
@dataclass
class RouteDrive:
    """One drive with ground truth: ``frames()`` yields ``(cloud, odometry LiDAR pose or None,
    ground-truth LiDAR pose)`` in drive order; ``sensor`` the preset named by the drive's
    ``sensor.yaml`` (None when it has none)."""

    path: Path
    frames: Callable[[], Iterator[tuple[Any, np.ndarray | None, np.ndarray]]]
    count: int
    sensor: str | None = None


def _sensor_name(folder: Path) -> str | None:
    import yaml

    p = folder / "sensor.yaml"
    if not p.exists():
        return None
    data = yaml.safe_load(p.read_text()) or {}
    name = data.get("preset") or data.get("name")
    return str(name) if name else None


def open_route_drive(path: str | Path, intensity_field: str | None = "intensity", odom_topic: str | None = None,
                     gt_topic: str | None = None) -> RouteDrive:
    """A drive from a KITTI-format session folder (``velodyne/``, ``poses.txt``: ``mptf
    simulate --format kitti``) or a bag with a ground-truth odometry topic (``/ground_truth``
    by default: ``mptf simulate --format rosbag``). ``ValueError`` naming what is missing."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"route drive {p} not found")
    if p.is_dir() and (p / "velodyne").is_dir():
        from mptf_ros.datasets.synthetic import read_session

        seq = read_session(p)

        def session_frames() -> Iterator[tuple[Any, None, np.ndarray]]:
            for i in range(len(seq)):
                yield seq[i], None, seq.poses[i]

        return RouteDrive(p, session_frames, len(seq), _sensor_name(p))
    from mptf_ros.datasets.rosbag import BagClouds

    source = BagClouds(p, odom_topic=odom_topic, gt_topic=gt_topic, intensity_field=intensity_field)
    if source.gt_topic is None:
        raise ValueError(f"bag {p} has no ground-truth topic (/ground_truth or --gt-topic): the protocol needs true poses")

    def bag_frames() -> Iterator[tuple[Any, np.ndarray | None, np.ndarray]]:
        for cloud, odom, gt in source:
            if gt is None:
                raise ValueError(f"{p}: no ground-truth pose within {source.gt.tolerance_s} s of the cloud at {cloud.stamp_s:.3f} s")
            yield cloud, odom, gt

    return RouteDrive(p, bag_frames, len(source), _sensor_name(p if p.is_dir() else p.parent))


@dataclass
class RouteDriveResult:
    """Ground truth of the frames run, the closures found and their grade."""

    poses: np.ndarray
    stamps_s: np.ndarray
    closures: np.ndarray
    grade: dict[str, Any]
    stats: dict[str, Any] = field(default_factory=dict)


def evaluate_route_drive(drive: RouteDrive, cfg: Any, progress: bool = False, radii: tuple[float, ...] = RADII,
                         min_gap_s: float = MIN_GAP_S) -> RouteDriveResult:
    """Run ``drive`` through ``PlaceRecognizer.from_config(cfg)`` (mapping mode) and grade the
    top-1 candidate of every keyframe with :func:`grade_closures`."""
    from mptf_ros.recognizer import PlaceRecognizer

    if cfg.mode != "mapping":
        raise ValueError("the route-drive protocol queries the drive's own past: mode must be mapping")
    rec = PlaceRecognizer.from_config(cfg)
    started = time.perf_counter()
    frame_of: dict[int, int] = {}
    poses: list[np.ndarray] = []
    stamps: list[float] = []
    closures: list[tuple[int, int]] = []
    it: Any = drive.frames()
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=drive.count, unit="scan", desc="route drive", dynamic_ncols=True)
    for k, (cloud, odom, gt) in enumerate(it):
        cands = rec.process(cloud, odom)
        poses.append(np.asarray(gt, dtype=np.float64))
        stamps.append(cloud.stamp_s)
        if rec.last_keyframe_id is not None:
            frame_of[int(rec.last_keyframe_id)] = k
        if cands and int(cands[0].match_id) in frame_of:
            closures.append((k, frame_of[int(cands[0].match_id)]))
    if not poses:
        raise ValueError(f"{drive.path}: no frames")
    p, s = np.stack(poses), np.asarray(stamps)
    c = np.asarray(closures, dtype=np.int64).reshape(-1, 2)
    stats = rec.stats.to_dict()
    stats.pop("last_ms", None)
    stats.update(descriptor=rec.descriptor.name, model_sha256=rec.descriptor.model_sha256,
                 distance_threshold=rec.distance_threshold, sensor=cfg.sensor,
                 projection_geometry=rec.descriptor.sensor.name,
                 seconds=round(time.perf_counter() - started, 1))
    rec.close()
    return RouteDriveResult(p, s, c, grade_closures(p, s, c, radii, min_gap_s), stats)


def write_closures_csv(path: str | Path, closures: np.ndarray, stamps_s: np.ndarray | None = None) -> Path:
    """``query_frame,match_frame`` (and their stamps when given), one closure a line."""
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["query_frame", "match_frame"] + (["query_stamp", "match_stamp"] if stamps_s is not None else []))
        for q, m in np.asarray(closures, dtype=np.int64).reshape(-1, 2):
            w.writerow([int(q), int(m)] + ([repr(float(stamps_s[q])), repr(float(stamps_s[m]))] if stamps_s is not None else []))
    return path


def read_closures_csv(path: str | Path) -> np.ndarray:
    """(K, 2) frame indices from a CSV with ``query_frame`` and ``match_frame`` columns."""
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise ValueError(f"cannot read closures file {path}: {err}") from err
    if rows and not {"query_frame", "match_frame"} <= set(rows[0]):
        raise ValueError(f"{path}: needs the columns query_frame and match_frame, got {sorted(rows[0])}")
    try:
        return np.array([(int(r["query_frame"]), int(r["match_frame"])) for r in rows], dtype=np.int64).reshape(-1, 2)
    except ValueError as err:
        raise ValueError(f"{path}: frame indices must be integers: {err}") from err
