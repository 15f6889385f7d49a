"""Trajectory error against ground truth, with evo: the rigid (SE(3), no scale) Umeyama
alignment of a trajectory onto its ground truth, APE and RPE, as ``evo_ape -a`` and
``evo_rpe`` give them. The one home of trajectory errors (``mptf slam``'s summary and plot)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["trajectory_metrics", "aligned_positions", "rigid_alignment"]


def trajectory_metrics(estimate: Sequence[np.ndarray], truth: Sequence[np.ndarray], rpe_delta_m: float = 10.0) -> dict[str, float]:
    """evo APE (translation, after a rigid SE(3) Umeyama alignment, as ``evo_ape -a``) and RPE
    (translation over ``rpe_delta_m`` metres of travel) of index-paired LiDAR poses."""
    import copy

    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    stamps = np.arange(len(truth), dtype=np.float64)
    ref = PoseTrajectory3D(poses_se3=[np.asarray(T, dtype=np.float64) for T in truth], timestamps=stamps)
    est = PoseTrajectory3D(poses_se3=[np.asarray(T, dtype=np.float64) for T in estimate], timestamps=stamps.copy())
    aligned = copy.deepcopy(est)
    aligned.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    out = {
        "ape_rmse_m": float(ape.get_statistic(metrics.StatisticsType.rmse)),
        "ape_median_m": float(ape.get_statistic(metrics.StatisticsType.median)),
        "ape_max_m": float(ape.get_statistic(metrics.StatisticsType.max)),
        "path_length_m": float(ref.path_length),
    }
    if ref.path_length > 2 * rpe_delta_m:
        rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=rpe_delta_m, delta_unit=metrics.Unit.meters,
                          all_pairs=False)
        rpe.process_data((ref, est))
        out[f"rpe_rmse_m_per_{rpe_delta_m:g}m"] = float(rpe.get_statistic(metrics.StatisticsType.rmse))
    return out


def rigid_alignment(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform (no scale) that carries ``points`` (N, 3) onto ``reference``
    (N, 3) best (evo's Umeyama, as ``evo_ape -a``); N >= 3."""
    from evo.core.geometry import umeyama_alignment

    R, t, _ = umeyama_alignment(np.asarray(points, dtype=np.float64).T, np.asarray(reference, dtype=np.float64).T,
                                with_scale=False)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def aligned_positions(poses: Sequence[np.ndarray], truth: Sequence[np.ndarray | None]) -> np.ndarray:
    """Positions after the rigid fit onto the ground truth (evo's Umeyama, as APE), or as they
    are without it."""
    xyz = np.array([T[:3, 3] for T in poses])
    rows = [i for i, g in enumerate(truth) if g is not None]
    if len(rows) < 3:
        return xyz
    ref = np.array([truth[i][:3, 3] for i in rows])  # type: ignore[index]
    T = rigid_alignment(xyz[rows], ref)
    return xyz @ T[:3, :3].T + T[:3, 3]
