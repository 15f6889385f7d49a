"""Pose graph with loop closures (GTSAM): odometry chain + robust loop factors, batch or iSAM2.

Keyframe poses enter as absolute odometry poses; consecutive keyframes get a between-factor
with the odometry's relative motion, the first keyframe is fixed at its pose. Loop closures
``T_match_query`` (query pose expressed in the match frame, as published on
``/mptf/loop_candidates``) become between-factors under a robust kernel (Cauchy, Huber, ...)
so that a wrong closure that slipped through verification is down-weighted instead of
bending the map; ``robust="gnc"`` runs Graduated Non-Convexity (batch only) instead.
``incremental=True`` keeps an iSAM2 instance, the mode of the ``pose_graph`` node.

An optimisation that fails (a GTSAM exception, a non-finite estimate) is rolled back: the loop
factors added since the last good estimate are dropped (counted in ``failures`` and
``rolled_back``), the graph is rebuilt without them (iSAM2 cannot take a factor back) and
solved again; of several such loops only the offending ones stay out. ``loop_mahalanobis``
tells how far a proposed loop lies from the current estimate, in the estimate's own
uncertainty plus the loop noise: the consistency gate of
:class:`~mptf_ros.mapping.loop_closure_graph.LoopClosureGraph`.

Poses are 4x4 homogeneous matrices (rotation + translation, metres).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.poses import rotation_angle

#: What a failing solve raises from GTSAM's wrapper (indeterminant systems, cheirality, ...).
_SOLVER_ERRORS = (RuntimeError, ValueError, ArithmeticError)

__all__ = [
    "PoseGraph",
    "PoseGraphError",
    "LoopFactor",
    "ROBUST_KERNELS",
]

#: Names accepted by ``PoseGraph(robust=...)``; ``none`` is a plain Gaussian loop factor.
ROBUST_KERNELS = ("cauchy", "huber", "geman_mcclure", "tukey", "gnc", "none")


class PoseGraphError(RuntimeError):
    """The optimiser failed (e.g. an indeterminate system) and no rollback could help: the graph
    fails without its newest loops too. The estimate stays the last good one."""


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

    ``failures`` counts the solves that failed and were rolled back, ``rolled_back`` holds the
    loops that a rollback dropped, ``last_failure`` the newest failure's message.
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
        self._loop_covariance = np.diag(_sigmas(*loop_sigmas) ** 2)
        self._prior_noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(1e-6, 1e-6))
        self._chain_prior_noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(*chain_prior_sigmas))
        self._loop_noise = self._robust_noise()
        # Every factor with its loop (None for odometry, priors, edges), in the order added:
        # the record a rollback rebuilds the graph from.
        self._factors: list[tuple[Any, LoopFactor | None]] = []
        self._committed = 0  # factors in the last good estimate; the later ones are on trial
        self._graph = gtsam.NonlinearFactorGraph()  # every factor (batch mode, GNC)
        self._pending = gtsam.NonlinearFactorGraph()  # not yet given to iSAM2
        self._pending_values = gtsam.Values()
        self._estimate = gtsam.Values()  # latest good estimate, plus the initial guess of newer keys
        self._odometry: dict[int, np.ndarray] = {}
        self._order: list[int] = []
        self._loops: list[LoopFactor] = []
        self._known_inliers: list[int] = []
        self.failures = 0
        self.rolled_back: list[LoopFactor] = []
        self.last_failure = ""
        self._isam: Any = self._new_isam() if self.incremental else None

    @staticmethod
    def _new_isam() -> Any:
        import gtsam

        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1
        return gtsam.ISAM2(params)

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
            self._add_factor(gtsam.PriorFactorPose3(key, _pose3(T), self._prior_noise))
            guess = _pose3(T)
        elif new_chain_at is not None:
            guess = _pose3(_check_pose(new_chain_at, f"new chain start of keyframe {key}"))
            self._add_factor(gtsam.PriorFactorPose3(key, guess, self._chain_prior_noise))
        else:
            prev = self._order[-1]
            rel = _pose3(np.linalg.inv(self._odometry[prev]) @ T)
            self._add_factor(gtsam.BetweenFactorPose3(prev, key, rel, self._odom_noise))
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
        loop = LoopFactor(kq, km, T.copy())
        self._add_factor(gtsam.BetweenFactorPose3(km, kq, _pose3(T), self._loop_noise), loop=loop)
        self._loops.append(loop)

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
        self._add_factor(gtsam.BetweenFactorPose3(a, b, _pose3(T), noise))

    def _add_factor(self, factor: Any, loop: LoopFactor | None = None) -> None:
        if loop is None:  # odometry, priors and edges are inliers by construction (GNC)
            self._known_inliers.append(self._graph.size())
        self._factors.append((factor, loop))
        self._graph.add(factor)
        self._pending.add(factor)

    # -- optimisation ----------------------------------------------------------------------

    def optimize(self) -> None:
        """Optimise to convergence (batch LM / GNC), or update iSAM2 and iterate it.

        A failed solve is rolled back (see the module); ``PoseGraphError`` only when the graph
        fails without its newest loops too (the estimate then stays the last good one).
        """
        if self._order:
            self._solve(converge=True)

    def update(self) -> None:
        """Cheap step for every new keyframe: one iSAM2 update with the new factors (no extra
        relinearisation rounds); in batch mode the same as ``optimize``. Rolled back as
        ``optimize`` when it fails."""
        if not self.incremental:
            self.optimize()
            return
        if self._pending.size() == 0 and self._pending_values.size() == 0:
            return
        self._solve(converge=False)

    def _solve(self, converge: bool) -> None:
        try:
            estimate = self._run(converge)
            if not _finite(estimate):
                raise ArithmeticError("the optimised estimate is not finite")
            if not self.incremental and not math.isfinite(self._graph.error(estimate)):
                # Levenberg-Marquardt does not raise: it keeps the start when no step lowers an
                # infinite error, and so would stay stuck there from now on.
                raise ArithmeticError("the graph's error is not finite (a factor overflows)")
        except _SOLVER_ERRORS as err:
            self._roll_back(err, converge)
            return
        self._accept(estimate)

    def _run(self, converge: bool) -> Any:
        """One solve of the graph as it is; returns the new estimate (raises what GTSAM raises)."""
        import gtsam

        if self.incremental:
            result = self._isam.update(self._pending, self._pending_values)
            for _ in range(min(self.max_iterations, 20) if converge else 0):
                # Extra iSAM2 updates relinearise until no variable moves past the threshold.
                if result.getVariablesRelinearized() == 0:
                    break
                result = self._isam.update()
            return self._isam.calculateEstimate()
        if self.robust == "gnc" and self._loops:
            params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
            params.setLossType(gtsam.GncLossType.TLS)
            params.setKnownInliers(self._known_inliers)
            optimizer = gtsam.GncLMOptimizer(self._graph, self._estimate, params)
            # Inlier threshold on the factor error 0.5 * |r|^2 (r whitened, 6 dof).
            optimizer.setInlierCostThresholds(0.5 * self.robust_param**2 * 6.0)
            return optimizer.optimize()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.max_iterations)
        params.setRelativeErrorTol(1e-9)
        params.setAbsoluteErrorTol(1e-9)
        return gtsam.LevenbergMarquardtOptimizer(self._graph, self._estimate, params).optimize()

    def _accept(self, estimate: Any) -> None:
        import gtsam

        self._estimate = estimate
        self._committed = len(self._factors)
        self._pending = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()

    def _roll_back(self, err: Exception, converge: bool) -> None:
        """Back to the last good estimate without the loops on trial, then solve again: all
        of them out when there was one, else each one back in on its own, so only those that
        fail stay out."""
        self.failures += 1
        self.last_failure = " ".join(str(err).split())[:300] or type(err).__name__
        on_trial = [loop for _, loop in self._factors[self._committed:] if loop is not None]
        if not on_trial:
            self._rebuild(drop=[])
            raise PoseGraphError(f"pose graph optimisation failed: {self.last_failure}") from err
        self._rebuild(drop=on_trial)
        if len(on_trial) == 1:
            self.rolled_back.append(on_trial[0])
            self._solve(converge)  # the keyframes that came with it
            return
        try:
            self._solve(converge)
        except PoseGraphError:
            self.rolled_back.extend(on_trial)
            raise
        for loop in on_trial:
            self.add_loop(loop.key_query, loop.key_match, loop.T_match_query)
            self._solve(converge)

    def _rebuild(self, drop: list[LoopFactor]) -> None:
        """The factor record without ``drop``; every factor after the last good estimate on
        trial again, from that estimate (and the initial guesses of newer keys). iSAM2 holds
        what it was given: a fresh instance gets the whole graph."""
        import gtsam

        dropped = {id(loop) for loop in drop}
        good = self._factors[: self._committed]
        trial = [(f, loop) for f, loop in self._factors[self._committed:] if loop is None or id(loop) not in dropped]
        self._factors = []
        self._committed = 0
        self._graph = gtsam.NonlinearFactorGraph()
        self._pending = gtsam.NonlinearFactorGraph()
        self._known_inliers = []
        for factor, loop in good + trial:
            self._add_factor(factor, loop)
        self._committed = len(good)
        if self.incremental:
            self._isam = self._new_isam()
            self._pending_values = gtsam.Values(self._estimate)
        self._loops = [loop for _, loop in self._factors if loop is not None]

    def loop_mahalanobis(self, key_query: int, key_match: int, T_match_query: np.ndarray) -> float:
        """Squared Mahalanobis distance of a proposed loop from the current estimate.

        The residual is the loop factor's own (``Log(T_match_query^-1 * X_match^-1 X_query)``);
        its covariance is the estimate's joint marginal covariance of the two keyframes carried
        to their relative pose, plus the loop noise. Where the graph leaves the two keyframes
        loose (a long odometry chain, no loop near them) that covariance is wide and almost
        any loop fits; once loops tie them, a loop that disagrees with the graph lies far
        out. Compare with a chi-square quantile of 6 degrees of freedom. NaN when the
        covariance cannot be computed (an indeterminate graph). Incremental graphs are
        updated first (the keys must be in iSAM2).
        """
        import gtsam

        kq, km = int(key_query), int(key_match)
        T = _check_pose(T_match_query, "T_match_query")
        for k in (kq, km):
            if k not in self._odometry:
                raise ValueError(f"loop refers to keyframe {k}, which has no odometry pose yet")
        try:
            if self.incremental:
                self.update()
                cov = self._isam.jointMarginalCovariance(gtsam.KeyVector([km, kq]))
            else:
                cov = gtsam.Marginals(self._graph, self._estimate).jointMarginalCovariance(gtsam.KeyVector([km, kq]))
            S_mm, S_qq, S_mq = cov.at(km, km), cov.at(kq, kq), cov.at(km, kq)
        except (*_SOLVER_ERRORS, PoseGraphError):
            return float("nan")
        X_m, X_q = self._estimate.atPose3(km), self._estimate.atPose3(kq)
        relative = X_m.between(X_q)
        # X = X_hat Exp(xi) for both keys: the relative pose moves by xi_q - Ad(relative^-1) xi_m.
        A = relative.inverse().AdjointMap()
        S_rel = A @ S_mm @ A.T + S_qq - A @ S_mq - S_mq.T @ A.T
        residual = gtsam.Pose3.Logmap(_pose3(T).between(relative))
        S = S_rel + self._loop_covariance
        return float(residual @ np.linalg.solve(S, residual))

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


def _finite(estimate: Any) -> bool:
    import gtsam

    return bool(np.isfinite(gtsam.utilities.extractPose3(estimate)).all())


def _write_lines(path: str | Path, lines: list[str]) -> Path:
    """Write through a temporary file and a rename: a kill while writing (a second Ctrl-C at
    shutdown) leaves the previous file, never half of one."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text("\n".join(lines) + ("\n" if lines else ""))
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
