"""What ``mptf slam`` builds: its settings, the sessions (bags) with their keyframes, the loops
and local edges of the pose graph, and the result that :mod:`.slam_files` writes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.poses import interpolate_pose, invert

__all__ = ["SlamError", "SlamSettings", "SlamKeyframe", "Session", "Loop", "Edge", "SlamResult"]


class SlamError(ValueError):
    """``mptf slam`` cannot run as asked (no verification, no usable cloud, ...)."""


@dataclass(frozen=True)
class SlamSettings:
    """Settings of ``mptf slam`` beyond the recognizer's config (each a CLI option)."""

    keyframe_distance: float = 2.0  # m between keyframes, when the recognizer config sets none
    map_voxel: float = 0.4  # m, voxel of map.ply
    robust: str = "cauchy"  # loop factor kernel (pose_graph.ROBUST_KERNELS)
    robust_param: float = 1.0  # kernel width in sigmas
    odometry_sigmas: tuple[float, float] = (0.1, 0.01)  # m, rad per keyframe step
    loop_sigmas: tuple[float, float] = (0.2, 0.02)  # m, rad per loop
    loops_per_query: int = 1  # verified candidates of one keyframe used as loops, best first
    kept_residual_m: float = 1.0  # a loop whose residual after optimisation is under this is kept
    session_loops: int = 3  # agreeing loops needed to place a further session
    radius: float = 9.0  # m: a loop within this in the ground truth is true
    deskew: bool = True  # KISS-ICP: deskew with per-point times
    odometry_threads: int = 0  # KISS-ICP threads; 0: all cores
    keyframe_edges: tuple[int, ...] = (1, 3, 6)  # GICP from each keyframe to these earlier ones; (): none
    edge_sigmas: tuple[float, float] = (0.05, 0.002)  # m, rad of a keyframe GICP edge

    def __post_init__(self) -> None:
        if self.keyframe_distance <= 0 or self.map_voxel <= 0 or self.kept_residual_m <= 0 or self.radius <= 0:
            raise SlamError("keyframe_distance, map_voxel, kept_residual_m and radius must be positive")
        if self.loops_per_query < 1 or self.session_loops < 1 or self.odometry_threads < 0:
            raise SlamError("loops_per_query and session_loops must be >= 1, odometry_threads >= 0")
        if any(g < 1 for g in self.keyframe_edges) or len(self.edge_sigmas) != 2 or min(self.edge_sigmas) <= 0:
            raise SlamError(f"keyframe_edges must be keyframe gaps >= 1 and edge_sigmas two positive numbers, "
                            f"got {self.keyframe_edges}, {self.edge_sigmas}")


@dataclass
class SlamKeyframe:
    """One recognizer keyframe: its graph key, session, cloud index, odometry / ground-truth
    LiDAR poses and its cloud (voxelised, LiDAR frame) for the map."""

    key: int
    session: int
    index: int
    stamp: float
    odom: np.ndarray
    gt: np.ndarray | None
    cloud: np.ndarray


@dataclass
class Session:
    """One bag: every cloud's stamp, odometry and ground-truth LiDAR pose, and counters."""

    bag: str
    odometry_source: str
    stamps: list[float] = field(default_factory=list)
    odom: list[np.ndarray] = field(default_factory=list)
    gt: list[np.ndarray | None] = field(default_factory=list)
    keyframes: list[int] = field(default_factory=list)  # keys
    counts: dict[str, int] = field(default_factory=dict)
    placed: bool = False
    placement: dict[str, Any] = field(default_factory=dict)
    odometry_check: Any = None  # odometry.OdometryCheck of KISS-ICP odometry; None with an odometry topic


@dataclass
class Loop:
    """A loop factor of the graph and what became of it."""

    candidate: LoopCandidate
    key_query: int
    key_match: int
    T: np.ndarray  # T_match_query of the LiDAR frames (the candidate's is of the base frame)
    residual_m: float = math.nan
    residual_rad: float = math.nan
    kept: bool = False
    gt_distance_m: float = math.nan


@dataclass
class Edge:
    """A GICP registration between two nearby keyframes of one session: ``T`` is ``key_to``'s
    LiDAR pose in ``key_from``'s frame."""

    key_from: int
    key_to: int
    T: np.ndarray


@dataclass
class SlamResult:
    sessions: list[Session]
    keyframes: dict[int, SlamKeyframe]
    loops: list[Loop]
    edges: list[Edge]
    optimized: dict[int, np.ndarray]  # key -> optimised LiDAR pose (placed sessions only)
    summary: dict[str, Any]
    out_dir: Path | None = None

    def optimized_trajectory(self, s: int) -> list[np.ndarray] | None:
        """Every cloud's optimised pose in session ``s`` (None when the session is not placed):
        its odometry pose corrected by the keyframe corrections around it, interpolated."""
        sess = self.sessions[s]
        if not sess.placed or not sess.keyframes:
            return None
        kfs = [self.keyframes[k] for k in sess.keyframes]
        index = np.array([kf.index for kf in kfs])
        corr = [self.optimized[kf.key] @ invert(kf.odom) for kf in kfs]
        out = []
        for i, (t, T) in enumerate(zip(sess.stamps, sess.odom)):
            j = int(np.searchsorted(index, i, side="right")) - 1
            if j < 0:
                C = corr[0]
            elif j == len(kfs) - 1 or index[j] == i:
                C = corr[j]
            else:
                C = interpolate_pose(t, kfs[j].stamp, corr[j], kfs[j + 1].stamp, corr[j + 1])
            out.append(C @ T)
        return out
