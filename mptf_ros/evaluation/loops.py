"""Grading of a replay: which top-1 loop candidates are true, precision and recall, the plot.

One labelling (:func:`top1_labels`) decides which loops are true, and both the summary
(:func:`evaluate`) and the trajectory plot (:func:`plot_trajectory`) use it; localisation in
another session's map is graded by :func:`evaluate_localization` against both sessions'
ground truth.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.poses import relative_in_lidar, rotation_angle

__all__ = ["top1_labels", "evaluate", "evaluate_localization", "plot_trajectory"]

Keyframes = list[tuple[int, float, "np.ndarray | None"]]


def top1_labels(keyframes: Keyframes, candidates: list[LoopCandidate], radius: float = 9.0) -> list[tuple[int, int, float, bool]]:
    """``(query id, match id, ground distance, true)`` of every keyframe's top-1 candidate
    (the first one published for it) whose two keyframes have positions."""
    xyz = {int(k): p for k, _, p in keyframes if p is not None}
    seen: set[int] = set()
    out = []
    for c in candidates:
        q, m = int(c.query_id), int(c.match_id)
        if q in seen or q not in xyz or m not in xyz:
            continue
        seen.add(q)
        d = float(np.linalg.norm(xyz[q] - xyz[m]))
        out.append((q, m, d, d <= radius))
    return out


def evaluate(keyframes: list[tuple[int, float, np.ndarray | None]], candidates: list[LoopCandidate],
             radius: float = 9.0, exclude_recent_s: float = 30.0, exclude_recent_frames: int = 50,
             source: str = "ground_truth") -> dict[str, Any] | None:
    """Top-1 precision and recall of one mapping run (``None`` without positions).

    A keyframe *has a revisit* when an earlier keyframe outside the exclusion windows lies
    within ``radius`` metres; its top-1 candidate is true when the match lies within
    ``radius``. precision = true top-1 / keyframes with candidates; recall = true top-1 /
    keyframes with a revisit.
    """
    if not keyframes or any(p is None for _, _, p in keyframes):
        return None
    ids = np.array([k for k, _, _ in keyframes])
    stamps = np.array([s for _, s, _ in keyframes])
    xyz = np.stack([p for _, _, p in keyframes])
    row = {int(k): i for i, k in enumerate(ids)}
    revisits = 0
    for i in range(len(ids)):
        allowed = (stamps[: max(0, i - exclude_recent_frames)] <= stamps[i] - exclude_recent_s)
        if allowed.any() and (np.linalg.norm(xyz[: len(allowed)][allowed] - xyz[i], axis=1) <= radius).any():
            revisits += 1
    labels = top1_labels(keyframes, candidates, radius)
    tp = sum(ok for *_, ok in labels)
    fp = len(labels) - tp
    errors = [d for _, _, d, _ in labels]
    all_true = sum(
        float(np.linalg.norm(xyz[row[int(c.query_id)]] - xyz[row[int(c.match_id)]])) <= radius
        for c in candidates if int(c.query_id) in row and int(c.match_id) in row
    )
    return {
        "poses_from": source,
        "radius_m": radius,
        "keyframes_with_revisit": revisits,
        "true_positives": tp,
        "false_positives": fp,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / revisits if revisits else None,
        "all_candidates_precision": all_true / len(candidates) if candidates else None,
        "top1_position_error_median_m": float(np.median(errors)) if errors else None,
    }


def evaluate_localization(query_gt: dict[int, np.ndarray], keyframes: list[tuple[int, float, np.ndarray | None]],
                          database: Any, map_source: Any, candidates: list[LoopCandidate], radius: float = 9.0,
                          lidar_to_base: np.ndarray | None = None, map_poses: list[Any] | None = None) -> dict[str, Any] | None:
    """Top-1 precision and recall of a localisation run against a map, and the error of the
    verified poses, from the ground truth of both sessions (the map's by the stamps of its
    keyframes). A query *has a revisit* when a map keyframe lies within ``radius``.
    ``lidar_to_base``: the LiDAR's pose in the base frame the candidates' poses are given in.
    ``map_poses``: the robot's poses in the map (:class:`~mptf_ros.map_pose.MapPose`), graded
    after the map frame is aligned onto the ground truth's by the map keyframes' poses (a
    rigid fit: the map frame of ``mptf slam`` starts at the first keyframe)."""
    if map_source.gt_topic is None:
        return None
    map_gt = map_keyframe_truth(database, map_source)
    if not map_gt:
        return None
    map_xyz = np.stack([p[:3, 3] for p in map_gt.values()])
    revisits = sum(bool((np.linalg.norm(map_xyz - query_gt[k][:3, 3], axis=1) <= radius).any()) for k in query_gt)
    top1: dict[int, LoopCandidate] = {}
    for c in candidates:
        top1.setdefault(int(c.query_id), c)
    tp = fp = 0
    t_err: list[float] = []
    r_err: list[float] = []
    for q, c in top1.items():
        m = int(c.match_id)
        if q not in query_gt or m not in map_gt:
            continue
        ok = float(np.linalg.norm(query_gt[q][:3, 3] - map_gt[m][:3, 3])) <= radius
        tp += ok
        fp += not ok
        T = c.transform()
        if T is not None and ok:
            T_lidar = relative_in_lidar(T, lidar_to_base) if lidar_to_base is not None else T
            E = np.linalg.inv(np.linalg.inv(map_gt[m]) @ query_gt[q]) @ T_lidar
            t_err.append(float(np.linalg.norm(E[:3, 3])))
            r_err.append(math.degrees(rotation_angle(E)))
    return {
        "poses_from": "ground_truth of both bags",
        "radius_m": radius,
        "queries_with_revisit": revisits,
        "true_positives": tp,
        "false_positives": fp,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / revisits if revisits else None,
        "true_with_pose": len(t_err),
        "translation_error_median_m": float(np.median(t_err)) if t_err else None,
        "translation_error_p95_m": float(np.percentile(t_err, 95)) if t_err else None,
        "rotation_error_median_deg": float(np.median(r_err)) if r_err else None,
        **_grade_map_poses(map_poses or [], database, map_gt, query_gt, lidar_to_base),
    }


def map_keyframe_truth(database: Any, map_source: Any) -> dict[int, np.ndarray]:
    """The ground-truth pose of each map keyframe, by its stamp in the bag the map was made
    from (``map_source``, a ``BagClouds``); keyframes without one are left out."""
    truth = {int(k): map_source.gt.lookup(float(database.stamp(int(k)))) for k in database.keyframe_ids}
    return {k: p for k, p in truth.items() if p is not None}


def map_frame_in_truth(database: Any, map_gt: dict[int, np.ndarray]) -> np.ndarray | None:
    """The rigid transform that lays the map frame onto the ground truth's, fitted to the map
    keyframes' positions against their ground truth ``map_gt`` (:func:`map_keyframe_truth`);
    None with fewer than 3 posed keyframes."""
    from mptf_ros.evaluation.trajectory_error import rigid_alignment

    rows = [(database.pose(k), map_gt[k]) for k in map_gt if database.pose(k) is not None]
    if len(rows) < 3:
        return None
    return rigid_alignment(np.stack([m[:3, 3] for m, _ in rows]), np.stack([g[:3, 3] for _, g in rows]))


def _grade_map_poses(map_poses: list[Any], database: Any, map_gt: dict[int, np.ndarray],
                     query_gt: dict[int, np.ndarray], lidar_to_base: np.ndarray | None) -> dict[str, Any]:
    """Translation and yaw errors of the map poses against the queries' ground truth, in the
    ground truth's frame, and whether every covariance is finite and positive definite."""
    from mptf_ros.poses import invert, wrap_angle, yaw_of

    if not map_poses:
        return {"map_poses": 0}
    L = np.eye(4) if lidar_to_base is None else np.asarray(lidar_to_base, dtype=np.float64)
    rows = [(database.pose(k), map_gt[k]) for k in map_gt if database.pose(k) is not None]
    out: dict[str, Any] = {"map_poses": len(map_poses)}
    covs = [np.asarray(mp.covariance) for mp in map_poses]
    out["map_pose_covariances_positive_definite"] = bool(all(
        c.shape == (6, 6) and np.all(np.isfinite(c)) and np.linalg.eigvalsh(0.5 * (c + c.T))[0] > 0 for c in covs))
    align = map_frame_in_truth(database, map_gt)
    if align is None:
        return out
    residual = [float(np.linalg.norm((align @ m)[:3, 3] - g[:3, 3])) for m, g in rows]
    t_err, yaw_err = [], []
    for mp in map_poses:
        gt = query_gt.get(mp.query_id)
        if gt is None:
            continue
        base_gt = gt @ invert(L)
        est = align @ mp.pose
        t_err.append(float(np.linalg.norm(est[:3, 3] - base_gt[:3, 3])))
        yaw_err.append(abs(math.degrees(wrap_angle(yaw_of(est) - yaw_of(base_gt)))))
    out.update({
        "map_frame_alignment_rmse_m": float(np.sqrt(np.mean(np.square(residual)))),
        "map_pose_translation_error_median_m": float(np.median(t_err)) if t_err else None,
        "map_pose_translation_error_p95_m": float(np.percentile(t_err, 95)) if t_err else None,
        "map_pose_yaw_error_median_deg": float(np.median(yaw_err)) if yaw_err else None,
        "map_pose_yaw_error_p95_deg": float(np.percentile(yaw_err, 95)) if yaw_err else None,
    })
    return out


def plot_trajectory(path: Path, result: Any, radius: float = 9.0) -> None:
    """The keyframe trajectory (x, y) with one line per top-1 loop closure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xyz = np.stack([p for _, _, p in result.keyframes])
    row = {int(k): i for i, (k, _, _) in enumerate(result.keyframes)}
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.plot(xyz[:, 0], xyz[:, 1], "-", color="0.55", lw=1.0, label="trajectory")
    n_true = n_false = 0
    dots: dict[bool, list[np.ndarray]] = {True: [], False: []}
    for q, m, _, ok in top1_labels(result.keyframes, result.candidates, radius):
        a, b = xyz[row[q]], xyz[row[m]]
        n_true += ok
        n_false += not ok
        dots[ok].append(a)
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="tab:green" if ok else "tab:red", lw=1.2, alpha=0.8)
    for ok, colour in ((True, "tab:green"), (False, "tab:red")):
        pts = np.array(dots[ok]).reshape(-1, 3)
        label = f"{'true' if ok else 'false'} loop closures ({n_true if ok else n_false}): query keyframe, line to its match"
        ax.scatter(pts[:, 0], pts[:, 1], s=14, color=colour, zorder=3, label=label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{result.summary.get('descriptor', '')}: top-1 loop closures")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
