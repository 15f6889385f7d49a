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

import bisect
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "PoseGraph",
    "PoseGraphError",
    "LoopFactor",
    "LoopClosureGraph",
    "ROBUST_KERNELS",
    "ate_rmse",
    "interpolate_pose",
    "optimise_trajectory",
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


def ate_rmse(estimate: Mapping[int, np.ndarray], truth: Mapping[int, np.ndarray], align: bool = False) -> float:
    """Absolute trajectory error: RMSE of the translation difference over the shared keys.

    ``align=False``: no alignment, both trajectories must share their frame (the graph fixes
    the first pose). ``align=True``: after the rigid (rotation + translation, no scale) fit of
    the estimate onto the truth (Kabsch/Umeyama), as ``evo_ape -a``.
    """
    keys = sorted(set(estimate) & set(truth))
    if not keys:
        raise ValueError("no shared keys between the estimate and the ground truth")
    est = np.array([estimate[k][:3, 3] for k in keys], dtype=np.float64)
    ref = np.array([truth[k][:3, 3] for k in keys], dtype=np.float64)
    if align:
        mu_e, mu_r = est.mean(axis=0), ref.mean(axis=0)
        u, _, vt = np.linalg.svd((ref - mu_r).T @ (est - mu_e))
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        R = u @ d @ vt
        est = (est - mu_e) @ R.T + mu_r
    diff = est - ref
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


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

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> PoseGraph:
        """Build from a dict of constructor arguments (e.g. the ``pose_graph`` YAML section)."""
        import inspect

        known = set(inspect.signature(cls.__init__).parameters) - {"self"}
        unknown = set(config) - known
        if unknown:
            raise ValueError(f"unknown pose graph settings {sorted(unknown)}; known: {sorted(known)}")
        args = dict(config)
        for key in ("odometry_sigmas", "loop_sigmas", "chain_prior_sigmas"):
            if key in args:
                args[key] = tuple(args[key])
        return cls(**args)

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
            angle = math.acos(float(np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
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


# --------------------------------------------------------------------------- stream driver


def interpolate_pose(t: float, t0: float, T0: np.ndarray, t1: float, T1: np.ndarray) -> np.ndarray:
    """Pose at ``t`` between ``(t0, T0)`` and ``(t1, T1)``: linear translation, slerp rotation."""
    from scipy.spatial.transform import Rotation

    if t1 <= t0:
        return T0.copy()
    a = min(max((t - t0) / (t1 - t0), 0.0), 1.0)
    delta = Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).as_rotvec()
    out = np.eye(4)
    out[:3, :3] = T0[:3, :3] @ Rotation.from_rotvec(a * delta).as_matrix()
    out[:3, 3] = (1.0 - a) * T0[:3, 3] + a * T1[:3, 3]
    return out


def _rotation_angle(R: np.ndarray) -> float:
    return math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


class LoopClosureGraph:
    """A stamped odometry stream and loop candidates in, an optimised keyframe trajectory out.

    The transport-free core of the ``pose_graph`` node and of offline replay. Odometry samples
    become graph keyframes every ``keyframe_distance`` metres or ``keyframe_angle`` radians
    (or ``keyframe_interval`` seconds when > 0). A candidate's query and match stamps are
    matched to the nearest keyframes by stamp, and its ``T_match_query`` (between the two
    clouds, base frame) is carried over to those keyframes with the odometry between each
    cloud stamp and its keyframe (interpolated), so sparse keyframes lose no accuracy.
    Candidates need a pose and, when ``min_fitness > 0``, a fitness of at least that (NaN
    fails); at most ``max_loops_per_query`` of a message's candidates (best first) are used.
    A candidate newer than the newest odometry waits until odometry catches up (at most
    ``max_pending`` wait, the oldest is dropped first).
    """

    def __init__(
        self,
        graph: PoseGraph | None = None,
        keyframe_distance: float = 1.0,
        keyframe_angle: float = 0.2,
        keyframe_interval: float = 0.0,
        min_fitness: float = 0.3,
        max_loops_per_query: int = 1,
        max_pending: int = 1000,
        recent_odometry: int = 2000,
    ) -> None:
        if keyframe_distance <= 0 or keyframe_angle <= 0 or keyframe_interval < 0:
            raise ValueError("keyframe_distance and keyframe_angle must be positive, keyframe_interval >= 0")
        if not 0.0 <= min_fitness <= 1.0 or max_loops_per_query < 1 or max_pending < 1 or recent_odometry < 2:
            raise ValueError("need min_fitness in [0, 1], max_loops_per_query >= 1, max_pending >= 1, recent_odometry >= 2")
        self.graph = graph if graph is not None else PoseGraph(incremental=True)
        self.keyframe_distance = float(keyframe_distance)
        self.keyframe_angle = float(keyframe_angle)
        self.keyframe_interval = float(keyframe_interval)
        self.min_fitness = float(min_fitness)
        self.max_loops_per_query = int(max_loops_per_query)
        self.max_pending = int(max_pending)
        self._recent: deque[tuple[float, np.ndarray]] = deque(maxlen=int(recent_odometry))
        self._kf_stamps: list[float] = []
        self._kf_odom: list[np.ndarray] = []
        self._pending: list[tuple[float, float, np.ndarray]] = []
        self.counts: dict[str, int] = dict.fromkeys(
            ("odometry", "out_of_order", "keyframes", "candidates", "loops", "no_pose", "low_fitness",
             "no_odometry", "same_keyframe", "expired"),
            0,
        )

    # -- input -----------------------------------------------------------------------------

    @property
    def newest_stamp(self) -> float | None:
        return self._recent[-1][0] if self._recent else None

    @property
    def waiting(self) -> int:
        """Candidates waiting for odometry to reach their query stamp."""
        return len(self._pending)

    @property
    def keyframe_stamps(self) -> list[float]:
        return list(self._kf_stamps)

    def add_odometry(self, stamp: float, pose: np.ndarray) -> int | None:
        """Add one odometry sample; returns the new keyframe's key when it became one."""
        stamp = float(stamp)
        T = _check_pose(pose, "odometry pose")
        if not math.isfinite(stamp):
            raise ValueError(f"odometry stamp must be finite, got {stamp}")
        if self._recent and stamp <= self._recent[-1][0]:
            self.counts["out_of_order"] += 1
            return None
        self._recent.append((stamp, T))
        self.counts["odometry"] += 1
        key = None
        if self._is_keyframe(stamp, T):
            key = len(self._kf_stamps)
            self.graph.add_odometry(key, T)
            self._kf_stamps.append(stamp)
            self._kf_odom.append(T)
            self.counts["keyframes"] += 1
        self._retry_pending(stamp)
        return key

    def _is_keyframe(self, stamp: float, T: np.ndarray) -> bool:
        if not self._kf_stamps:
            return True
        rel = np.linalg.inv(self._kf_odom[-1]) @ T
        if np.linalg.norm(rel[:3, 3]) >= self.keyframe_distance or _rotation_angle(rel[:3, :3]) >= self.keyframe_angle:
            return True
        return self.keyframe_interval > 0 and stamp - self._kf_stamps[-1] >= self.keyframe_interval

    def add_candidates(self, candidates: Sequence[Any]) -> int:
        """Add the candidates of one message (``LoopCandidate``s, best first); returns loops added.

        Candidates whose query stamp is newer than the newest odometry wait (see the class).
        """
        usable = []
        for c in candidates:
            self.counts["candidates"] += 1
            T = c.transform()
            if T is None:
                self.counts["no_pose"] += 1
            elif self.min_fitness > 0 and not (c.fitness >= self.min_fitness):  # NaN fails
                self.counts["low_fitness"] += 1
            else:
                usable.append((float(c.query_stamp), float(c.match_stamp), T))
            if len(usable) == self.max_loops_per_query:
                break
        added = 0
        newest = self.newest_stamp
        for tq, tm, T in usable:
            if newest is None or tq > newest:
                self._pending.append((tq, tm, T))
                if len(self._pending) > self.max_pending:  # odometry stopped or a clock problem
                    del self._pending[0]
                    self.counts["expired"] += 1
            else:
                added += self._add_loop(tq, tm, T)
        return added

    def _retry_pending(self, newest: float) -> None:
        waiting = []
        for item in self._pending:
            if item[0] <= newest:
                self._add_loop(*item)
            else:
                waiting.append(item)
        self._pending = waiting

    def _add_loop(self, tq: float, tm: float, T_mq: np.ndarray) -> int:
        oq, om = self.odometry_at(tq), self.odometry_at(tm)
        if oq is None or om is None or not self._kf_stamps:
            self.counts["no_odometry"] += 1
            return 0
        kq, km = self.nearest_keyframe(tq), self.nearest_keyframe(tm)
        if kq == km:
            self.counts["same_keyframe"] += 1
            return 0
        T = np.linalg.inv(self._kf_odom[km]) @ om @ T_mq @ np.linalg.inv(oq) @ self._kf_odom[kq]
        self.graph.add_loop(kq, km, T)
        self.counts["loops"] += 1
        return 1

    # -- lookups ---------------------------------------------------------------------------

    def nearest_keyframe(self, stamp: float) -> int:
        """Key of the keyframe nearest in stamp to ``stamp``."""
        if not self._kf_stamps:
            raise ValueError("no keyframes yet")
        i = bisect.bisect_left(self._kf_stamps, stamp)
        options = [j for j in (i - 1, i) if 0 <= j < len(self._kf_stamps)]
        return min(options, key=lambda j: abs(self._kf_stamps[j] - stamp))

    def odometry_at(self, stamp: float) -> np.ndarray | None:
        """Odometry pose at ``stamp``, interpolated (recent samples, else keyframes).

        None outside the odometry, or when the two samples around ``stamp`` are too far apart
        to interpolate (dropped messages in a turn): turned more than ``keyframe_angle`` or
        travelled more than ten ``keyframe_distance``.
        """
        for stamps, poses in self._sources():
            if stamps and stamps[0] <= stamp <= stamps[-1]:
                i = bisect.bisect_left(stamps, stamp)
                if stamps[i] == stamp:
                    return poses[i].copy()
                rel = np.linalg.inv(poses[i - 1]) @ poses[i]
                if (
                    np.linalg.norm(rel[:3, 3]) > 10.0 * self.keyframe_distance
                    or _rotation_angle(rel[:3, :3]) > self.keyframe_angle
                ):
                    continue  # a gap here; the keyframes may still cover it
                return interpolate_pose(stamp, stamps[i - 1], poses[i - 1], stamps[i], poses[i])
        return None

    def _sources(self) -> list[tuple[list[float], list[np.ndarray]]]:
        recent_stamps = [s for s, _ in self._recent]
        recent_poses = [p for _, p in self._recent]
        newest = ([recent_stamps[-1]], [recent_poses[-1]]) if recent_stamps else ([], [])
        # Keyframes plus the newest sample cover everything from the first keyframe on.
        return [(recent_stamps, recent_poses), (self._kf_stamps + newest[0], self._kf_odom + newest[1])]

    # -- output ----------------------------------------------------------------------------

    def optimize(self) -> None:
        self.graph.optimize()

    def trajectory(self) -> list[tuple[float, np.ndarray]]:
        """(stamp, optimised pose) of every keyframe, oldest first."""
        poses = self.graph.poses()
        return [(self._kf_stamps[k], poses[k]) for k in range(len(self._kf_stamps))]

    def current_pose(self) -> np.ndarray | None:
        """The newest odometry pose corrected by the optimisation of the last keyframe."""
        if not self._kf_stamps:
            return None
        return self.map_to_odom() @ self._recent[-1][1]

    def map_to_odom(self) -> np.ndarray:
        """The correction of the newest keyframe, its optimised pose times the inverse of its
        odometry pose (identity before the first keyframe): map pose = this @ odometry pose."""
        if not self._kf_stamps:
            return np.eye(4)
        k = len(self._kf_stamps) - 1
        return self.graph.pose(k) @ np.linalg.inv(self._kf_odom[k])

    def write_tum(self, path: str | Path) -> Path:
        """The optimised keyframe trajectory as TUM (stamps in seconds)."""
        return self.graph.write_tum(path, self._kf_stamps)

    def write_kitti(self, path: str | Path) -> Path:
        return self.graph.write_kitti(path)


def optimise_trajectory(
    odometry: Sequence[tuple[float, np.ndarray]], candidates: Sequence[Any], **settings: Any
) -> LoopClosureGraph:
    """Offline: all odometry ``(stamp, 4x4)``, then all candidates, then one batch optimisation.

    ``settings`` go to ``LoopClosureGraph`` (``graph=PoseGraph(...)`` included); the default
    graph here is a batch Cauchy graph.
    """
    settings.setdefault("graph", PoseGraph(robust="cauchy", incremental=False))
    driver = LoopClosureGraph(**settings)
    for stamp, pose in sorted(odometry, key=lambda sp: sp[0]):
        driver.add_odometry(stamp, pose)
    by_query: dict[float, list[Any]] = {}
    for c in candidates:
        by_query.setdefault(float(c.query_stamp), []).append(c)
    for _, group in sorted(by_query.items()):
        driver.add_candidates(group)
    driver.optimize()
    return driver
