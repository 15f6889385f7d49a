"""The files ``mptf slam`` writes (see :mod:`mptf_ros.mapping.slam`): trajectories (TUM and KITTI,
with evo's writers), ``loops.csv``, ``map.ply``, ``trajectory.png``, ``summary.json`` and the
config it ran with."""

from __future__ import annotations

import csv
import json
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mptf_ros.config_files import render_yaml
from mptf_ros.evaluation.trajectory_error import aligned_positions
from mptf_ros.mapping.slam_data import SlamError

if TYPE_CHECKING:
    from mptf_ros.config import RecognizerConfig
    from mptf_ros.mapping.slam_data import SlamResult, SlamSettings

__all__ = ["check_output_dir", "write_results", "write_ply", "plot_trajectories", "voxelise"]


def check_output_dir(out: Path) -> None:
    """``SlamError`` (one line) when the results could not be written into ``out``: it is an
    existing file, a folder on the way to it is a file or cannot be created, or the folder
    (or, before it exists, the nearest existing folder above it) cannot be written into.
    Checked before the run, so a long run does not end in a traceback; nothing is left
    behind (a probe file is created and removed)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SlamError(f"--out {out} is an existing file, not a folder")
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise SlamError(f"--out {out} cannot be created: {existing} is a file")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        what = "is not writable" if existing == out else f"cannot be created: {existing} is not writable"
        raise SlamError(f"--out {out} {what} ({err.strerror or err})") from None


def voxelise(xyz: np.ndarray, voxel: float) -> np.ndarray:
    import small_gicp

    if len(xyz) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    down = small_gicp.voxelgrid_sampling(np.ascontiguousarray(xyz, dtype=np.float64), float(voxel))
    return np.asarray(down.points())[:, :3].astype(np.float32)


def _write_trajectory(stem: Path, stamps: Sequence[float], poses: Sequence[np.ndarray]) -> None:
    """``stem.tum`` and ``stem.kitti`` with evo's own writers (what ``evo_ape`` reads)."""
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    tum, kitti = stem.with_suffix(".tum"), stem.with_suffix(".kitti")
    if not poses:
        tum.write_text("")
        kitti.write_text("")
        return
    traj = PoseTrajectory3D(poses_se3=[np.asarray(T, dtype=np.float64) for T in poses],
                            timestamps=np.asarray(stamps, dtype=np.float64))
    file_interface.write_tum_trajectory_file(str(tum), traj)
    file_interface.write_kitti_poses_file(str(kitti), traj)


def write_ply(path: Path, xyz: np.ndarray) -> Path:
    """A binary little-endian PLY of float32 x, y, z (MeshLab, CloudCompare, Open3D, RViz tools)."""
    pts = np.ascontiguousarray(xyz, dtype="<f4")
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    with path.open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(pts.tobytes())
    return path


def write_results(out: Path, result: SlamResult, cfg: RecognizerConfig, settings: SlamSettings) -> Path:
    """Every output file; ``summary.json`` last, listing them."""
    out.mkdir(parents=True, exist_ok=True)
    _write_trajectory(out / "odometry", [t for s in result.sessions for t in s.stamps],
                      [T for s in result.sessions for T in s.odom])
    opt_stamps, opt_poses = [], []
    for s, sess in enumerate(result.sessions):
        traj = result.optimized_trajectory(s)
        if traj is not None:
            opt_stamps += sess.stamps
            opt_poses += traj
    _write_trajectory(out / "optimized", opt_stamps, opt_poses)
    if any(g is not None for s in result.sessions for g in s.gt):
        rows = [(t, g) for s in result.sessions for t, g in zip(s.stamps, s.gt) if g is not None]
        _write_trajectory(out / "ground_truth", [t for t, _ in rows], [g for _, g in rows])
    with (out / "loops.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["query_id", "match_id", "query_session", "match_session", "query_stamp", "match_stamp",
                    "distance", "fitness", "residual_m", "residual_rad", "kept", "gt_distance_m"])
        for lp in result.loops:
            c = lp.candidate
            w.writerow([lp.key_query, lp.key_match, result.keyframes[lp.key_query].session,
                        result.keyframes[lp.key_match].session, f"{c.query_stamp:.9f}", f"{c.match_stamp:.9f}",
                        f"{c.distance:.6g}", f"{c.fitness:.4f}", f"{lp.residual_m:.4f}", f"{lp.residual_rad:.5f}",
                        int(lp.kept), f"{lp.gt_distance_m:.3f}"])
    clouds = [kf.cloud @ result.optimized[k][:3, :3].T.astype(np.float32) + result.optimized[k][:3, 3].astype(np.float32)
              for k, kf in result.keyframes.items() if k in result.optimized]
    world = voxelise(np.concatenate(clouds), settings.map_voxel) if clouds else np.zeros((0, 3), np.float32)
    write_ply(out / "map.ply", world)
    result.summary["map_points"] = int(len(world))
    (out / "config.yaml").write_text(render_yaml(cfg, ros=False))
    plot_trajectories(out / "trajectory.png", result)
    result.summary["files"] = sorted(p.name for p in out.iterdir() if p.is_file()) + ["summary.json"]
    (out / "summary.json").write_text(json.dumps(result.summary, indent=2, default=_json_default) + "\n")
    return out


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def plot_trajectories(path: Path, result: SlamResult) -> Path:
    """Odometry, optimised trajectory and ground truth (x, y), with the loops: kept (green),
    overruled by the robust kernel (grey), kept but false in the ground truth (red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    has_gt = False
    all_opt_truth: list[np.ndarray | None] = []
    all_opt: list[np.ndarray] = []
    for s, sess in enumerate(result.sessions):
        suffix = "" if len(result.sessions) == 1 else f" {s}"
        if any(g is not None for g in sess.gt):
            has_gt = True
            gt = np.array([g[:3, 3] for g in sess.gt if g is not None])
            ax.plot(gt[:, 0], gt[:, 1], "-", color="black", lw=2.2, alpha=0.35, label="ground truth" if s == 0 else None)
        odo = aligned_positions(sess.odom, sess.gt)
        ax.plot(odo[:, 0], odo[:, 1], "-", color="tab:orange", lw=1.0, label=f"odometry{suffix}" + (" (aligned)" if has_gt else ""))
        traj = result.optimized_trajectory(s)
        if traj is not None:
            all_opt += traj
            all_opt_truth += sess.gt
    if all_opt:
        opt = aligned_positions(all_opt, all_opt_truth) if has_gt else np.array([T[:3, 3] for T in all_opt])
        ax.plot(opt[:, 0], opt[:, 1], "-", color="tab:blue", lw=1.2, label="optimised" + (" (aligned)" if has_gt else ""))
        # the loops on the optimised keyframes, in the plotted frame
        key_row: dict[int, int] = {}
        row = 0
        for s, sess in enumerate(result.sessions):
            if result.optimized_trajectory(s) is None:
                continue
            for k in sess.keyframes:
                key_row[k] = row + result.keyframes[k].index
            row += len(sess.stamps)
        styles = {"kept": ("tab:green", 0.9, "kept loops"), "overruled": ("0.6", 0.6, "overruled by the robust kernel"),
                  "false": ("tab:red", 2.0, "kept, false in the ground truth")}
        used: set[str] = set()
        for lp in result.loops:
            if lp.key_query not in key_row or lp.key_match not in key_row:
                continue
            kind = "kept" if lp.kept else "overruled"
            if lp.kept and lp.gt_distance_m > 9.0:
                kind = "false"
            colour, lw, label = styles[kind]
            a, b = opt[key_row[lp.key_query]], opt[key_row[lp.key_match]]
            ax.plot([a[0], b[0]], [a[1], b[1]], "-", color=colour, lw=lw, label=None if kind in used else label)
            used.add(kind)
    ev = result.summary.get("evaluation") or {}
    title = "mptf slam"
    if len(result.sessions) == 1 and "optimized" in ev:
        title += f": APE {ev['odometry']['ape_rmse_m']:.2f} m (odometry) -> {ev['optimized']['ape_rmse_m']:.2f} m"
    ax.set_title(title)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
