"""Pose graph with loop closures (GTSAM): odometry chain + robust loop factors, batch or iSAM2.

Keyframe poses enter as absolute odometry poses; consecutive keyframes get a between-factor
with the odometry's relative motion, the first keyframe is fixed at its pose. Loop closures
``T_match_query`` (query pose expressed in the match frame, as published on
``/mptf/loop_candidates``) become between-factors under a robust kernel (Cauchy, Huber, ...)
so that a wrong closure that slipped through verification is down-weighted instead of
bending the map; ``robust="gnc"`` runs Graduated Non-Convexity (batch only) instead.
``incremental=True`` keeps an iSAM2 instance, the mode of the ``pose_graph`` node.

Poses are 4x4 homogeneous matrices (rotation + translation, metres).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.poses import rotation_angle

__all__ = [
    "PoseGraph",
    "PoseGraphError",
    "LoopFactor",
    "ROBUST_KERNELS",
]

#: Names accepted by ``PoseGraph(robust=...)``; ``none`` is a plain Gaussian loop factor.
ROBUST_KERNELS = ("cauchy", "huber", "geman_mcclure", "tukey", "gnc", "none")


class PoseGraphError(RuntimeError):
    """The optimiser failed (e.g. an indeterminate system)."""


@dataclass(frozen=True)
class LoopFactor:
    """One loop closure as added: ``T_match_query`` between keyframes ``key_match`` and ``key_query``."""

    key_query: int
    key_match: int
    T_match_query: np.ndarray


def _check_pose(pose: Any, name: str) -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite 4x4 pose matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return T


def _pose3(T: np.ndarray) -> Any:
    import gtsam

    # Re-orthonormalise: poses from float32 messages are rigid only to ~1e-7.
    u, _, vt = np.linalg.svd(T[:3, :3])
    R = u @ vt
    return gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*T[:3, 3]))


def _sigmas(translation: float, rotation: float) -> np.ndarray:
    # GTSAM Pose3 tangent order: rotation (rx, ry, rz) first, then translation.
    return np.array([rotation] * 3 + [translation] * 3, dtype=np.float64)


class PoseGraph:
    """Keyframe pose graph: odometry between-factors, robust loop factors, batch LM or iSAM2.

    Args:
        odometry_sigmas: (translation m, rotation rad) standard deviation of one odometry step.
        loop_sigmas: (translation m, rotation rad) standard deviation of a loop closure.
        robust: loop factor kernel, one of ``ROBUST_KERNELS``; ``gnc`` = Graduated
            Non-Convexity with a truncated-least-squares loss on the loop factors (batch only).
        robust_param: kernel width in whitened units (sigmas); for ``gnc`` the inlier
            threshold on the whitened loop residual.
        incremental: keep an iSAM2 instance and update it on ``optimize()`` (the node's mode).
        max_iterations: iterations of the batch optimiser / extra iSAM2 updates per ``optimize``.
        chain_prior_sigmas: (translation m, rotation rad) of the weak prior on the first key
            of a further odometry chain (``add_odometry(..., new_chain_at=...)``).
    """

    def __init__(
        self,
        odometry_sigmas: tuple[float, float] = (0.1, 0.01),
        loop_sigmas: tuple[float, float] = (0.2, 0.02),
        robust: str = "cauchy",
        robust_param: float = 1.0,
        incremental: bool = False,
        max_iterations: int = 100,
        chain_prior_sigmas: tuple[float, float] = (10.0, 0.3),
    ) -> None:
        import gtsam

        robust = robust.lower()
        if robust not in ROBUST_KERNELS:
            raise ValueError(f"unknown robust kernel {robust!r}; choose one of {list(ROBUST_KERNELS)}")
        if robust == "gnc" and incremental:
            raise ValueError("GNC is a batch method: use robust='gnc' with incremental=False")
        if robust_param <= 0 or max_iterations < 1:
            raise ValueError("robust_param must be positive and max_iterations >= 1")
        for name, pair in (("odometry_sigmas", odometry_sigmas), ("loop_sigmas", loop_sigmas),
                           ("chain_prior_sigmas", chain_prior_sigmas)):
            if len(pair) != 2 or min(pair) <= 0:
                raise ValueError(f"{name} must be two positive numbers (translation m, rotation rad), got {pair}")
        self.robust = robust
        self.robust_param = float(robust_param)
        self.incremental = bool(incremental)
        self.max_iterations = int(max_iterations)
        self._odom_noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(*odometry_sigmas))
        self._loop_base = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(*loop_sigmas))
        self._prior_noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(1e-6, 1e-6))
        self._chain_prior_noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(*chain_prior_sigmas))
        self._loop_noise = self._robust_noise()
        self._graph = gtsam.NonlinearFactorGraph()  # every factor (batch mode, GNC)
        self._pending = gtsam.NonlinearFactorGraph()  # not yet given to iSAM2
        self._pending_values = gtsam.Values()
        self._estimate = gtsam.Values()  # latest estimate of every key
        self._odometry: dict[int, np.ndarray] = {}
        self._order: list[int] = []
        self._loops: list[LoopFactor] = []
        self._known_inliers: list[int] = []
        self._isam: Any = None
        if self.incremental:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(0.01)
            params.relinearizeSkip = 1
            self._isam = gtsam.ISAM2(params)

    def _robust_noise(self) -> Any:
        import gtsam

        est = gtsam.noiseModel.mEstimator
        k = self.robust_param
        kernels = {
            "cauchy": lambda: est.Cauchy.Create(k),
            "huber": lambda: est.Huber.Create(k),
            "geman_mcclure": lambda: est.GemanMcClure.Create(k),
            "tukey": lambda: est.Tukey.Create(k),
        }
        if self.robust not in kernels:  # none, gnc: Gaussian factors (GNC re-weights them itself)
            return self._loop_base
        return gtsam.noiseModel.Robust.Create(kernels[self.robust](), self._loop_base)

    # -- building --------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, key: object) -> bool:
        return key in self._odometry

    @property
    def keys(self) -> list[int]:
        """Keyframe keys in the order they were added."""
        return list(self._order)

    @property
    def loops(self) -> list[LoopFactor]:
        return list(self._loops)

    def odometry(self, key: int) -> np.ndarray:
        """The absolute odometry pose given for ``key``."""
        return self._odometry[int(key)].copy()

    def add_odometry(self, key: int, pose_4x4: np.ndarray, new_chain_at: np.ndarray | None = None) -> None:
        """Add keyframe ``key`` at its absolute odometry pose; chain it to the previous keyframe.

        ``new_chain_at``: ``key`` starts a new odometry chain (another session, in its own
        odometry frame) instead, its initial estimate this map pose under a weak prior
        (``chain_prior_sigmas``); loop factors tie the chain to the others.
        """
        import gtsam

        key = int(key)
        if key < 0:
            raise ValueError(f"keyframe keys must be non-negative, got {key}")
        if key in self._odometry:
            raise ValueError(f"keyframe {key} was already added")
        T = _check_pose(pose_4x4, f"odometry pose of keyframe {key}")
        if not self._order:
            if new_chain_at is not None:
                raise ValueError("the first keyframe is fixed at its odometry pose: it cannot start a new chain")
            self._add_factor(gtsam.PriorFactorPose3(key, _pose3(T), self._prior_noise), inlier=True)
            guess = _pose3(T)
        elif new_chain_at is not None:
            guess = _pose3(_check_pose(new_chain_at, f"new chain start of keyframe {key}"))
            self._add_factor(gtsam.PriorFactorPose3(key, guess, self._chain_prior_noise), inlier=True)
        else:
            prev = self._order[-1]
            rel = _pose3(np.linalg.inv(self._odometry[prev]) @ T)
            self._add_factor(gtsam.BetweenFactorPose3(prev, key, rel, self._odom_noise), inlier=True)
            guess = self._estimate.atPose3(prev).compose(rel)
        self._odometry[key] = T
        self._order.append(key)
        self._estimate.insert(key, guess)
        self._pending_values.insert(key, guess)

    def add_loop(self, key_query: int, key_match: int, T_match_query: np.ndarray) -> None:
        """Add a robust loop factor: the query keyframe's pose in the match keyframe's frame."""
        import gtsam

        kq, km = int(key_query), int(key_match)
        for k in (kq, km):
            if k not in self._odometry:
                raise ValueError(f"loop refers to keyframe {k}, which has no odometry pose yet")
        if kq == km:
            raise ValueError(f"a loop needs two different keyframes, got {kq} twice")
        T = _check_pose(T_match_query, "T_match_query")
        self._add_factor(gtsam.BetweenFactorPose3(km, kq, _pose3(T), self._loop_noise), inlier=False)
        self._loops.append(LoopFactor(kq, km, T.copy()))

    def add_edge(self, key_from: int, key_to: int, T_from_to: np.ndarray, sigmas: tuple[float, float]) -> None:
        """A Gaussian between-factor measured by registering two keyframes (nearby keyframes of
        one chain, say): ``key_to``'s pose in ``key_from``'s frame, with its own (translation m,
        rotation rad) standard deviation. Not a loop: no robust kernel, not in ``loops``."""
        import gtsam

        a, b = int(key_from), int(key_to)
        for k in (a, b):
            if k not in self._odometry:
                raise ValueError(f"edge refers to keyframe {k}, which has no odometry pose yet")
        if a == b or len(sigmas) != 2 or min(sigmas) <= 0:
            raise ValueError(f"an edge needs two different keyframes and two positive sigmas, got {a}, {b}, {sigmas}")
        T = _check_pose(T_from_to, "edge transform")
        noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(*sigmas))
        self._add_factor(gtsam.BetweenFactorPose3(a, b, _pose3(T), noise), inlier=True)

    def _add_factor(self, factor: Any, inlier: bool) -> None:
        if inlier:
            self._known_inliers.append(self._graph.size())
        self._graph.add(factor)
        self._pending.add(factor)

    # -- optimisation ----------------------------------------------------------------------

    def optimize(self) -> None:
        """Optimise to convergence (batch LM / GNC), or update iSAM2 and iterate it."""
        import gtsam

        if not self._order:
            return
        try:
            if self.incremental:
                result = self._isam.update(self._pending, self._pending_values)
                for _ in range(min(self.max_iterations, 20)):
                    # Extra iSAM2 updates relinearise until no variable moves past the threshold.
                    if result.getVariablesRelinearized() == 0:
                        break
                    result = self._isam.update()
                self._estimate = self._isam.calculateEstimate()
            elif self.robust == "gnc" and self._loops:
                params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
                params.setLossType(gtsam.GncLossType.TLS)
                params.setKnownInliers(self._known_inliers)
                optimizer = gtsam.GncLMOptimizer(self._graph, self._estimate, params)
                # Inlier threshold on the factor error 0.5 * |r|^2 (r whitened, 6 dof).
                optimizer.setInlierCostThresholds(0.5 * self.robust_param**2 * 6.0)
                self._estimate = optimizer.optimize()
            else:
                params = gtsam.LevenbergMarquardtParams()
                params.setMaxIterations(self.max_iterations)
                params.setRelativeErrorTol(1e-9)
                params.setAbsoluteErrorTol(1e-9)
                self._estimate = gtsam.LevenbergMarquardtOptimizer(self._graph, self._estimate, params).optimize()
        except RuntimeError as err:
            raise PoseGraphError(f"pose graph optimisation failed: {err}") from err
        self._pending = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()

    def update(self) -> None:
        """Cheap step for every new keyframe: one iSAM2 update with the new factors (no extra
        relinearisation rounds); in batch mode the same as ``optimize``."""
        import gtsam

        if not self.incremental:
            self.optimize()
            return
        if self._pending.size() == 0 and self._pending_values.size() == 0:
            return
        try:
            self._isam.update(self._pending, self._pending_values)
        except RuntimeError as err:
            raise PoseGraphError(f"pose graph update failed: {err}") from err
        self._estimate = self._isam.calculateEstimate()
        self._pending = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()

    # -- results ---------------------------------------------------------------------------

    def pose(self, key: int) -> np.ndarray:
        """Latest estimate of keyframe ``key`` (odometry-chained until optimised)."""
        return np.asarray(self._estimate.atPose3(int(key)).matrix(), dtype=np.float64)

    def poses(self) -> dict[int, np.ndarray]:
        """Latest estimate of every keyframe: ``{key: 4x4}``, in insertion order."""
        return {k: self.pose(k) for k in self._order}

    def loop_errors(self) -> list[tuple[LoopFactor, float, float]]:
        """Each loop with its residual under the current estimate: (loop, metres, radians)."""
        out = []
        for loop in self._loops:
            pred = np.linalg.inv(self.pose(loop.key_match)) @ self.pose(loop.key_query)
            E = np.linalg.inv(loop.T_match_query) @ pred
            angle = rotation_angle(E)
            out.append((loop, float(np.linalg.norm(E[:3, 3])), angle))
        return out

    def write_tum(self, path: str | Path, stamps: Mapping[int, float] | Sequence[float]) -> Path:
        """TUM trajectory ``t x y z qx qy qz qw`` (one keyframe a line, evo ``tum`` format).

        ``stamps``: seconds per key (a mapping) or per keyframe in insertion order (a sequence).
        """
        if isinstance(stamps, Mapping):
            missing = [k for k in self._order if k not in stamps]
            if missing:
                raise ValueError(f"no stamp for keyframes {missing[:5]}")
            times = [float(stamps[k]) for k in self._order]
        else:
            times = [float(s) for s in stamps]
            if len(times) != len(self._order):
                raise ValueError(f"{len(times)} stamps for {len(self._order)} keyframes")
        lines = []
        for t, key in zip(times, self._order):
            pose = self._estimate.atPose3(key)
            q = pose.rotation().toQuaternion()
            x, y, z = pose.translation()
            lines.append(f"{t:.9f} {x:.6f} {y:.6f} {z:.6f} {q.x():.9f} {q.y():.9f} {q.z():.9f} {q.w():.9f}")
        return _write_lines(path, lines)

    def write_kitti(self, path: str | Path) -> Path:
        """KITTI trajectory: the 3x4 pose of each keyframe row major, one a line (evo ``kitti``)."""
        lines = [" ".join(f"{v:.9e}" for v in self.pose(k)[:3].ravel()) for k in self._order]
        return _write_lines(path, lines)


def _write_lines(path: str | Path, lines: list[str]) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + ("\n" if lines else ""))
    return out
