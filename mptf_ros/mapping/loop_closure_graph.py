"""A stamped odometry stream and loop candidates in, an optimised keyframe trajectory out:
:class:`LoopClosureGraph` drives a :class:`~mptf_ros.mapping.pose_graph.PoseGraph` for the
``pose_graph`` node and for offline replay (:func:`optimise_trajectory`)."""

from __future__ import annotations

import bisect
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.mapping.pose_graph import PoseGraph, PoseGraphError, _check_pose
from mptf_ros.poses import interpolate_pose, pose_from_xyzquat, rotation_angle

__all__ = ["LoopClosureGraph", "optimise_trajectory", "pose_problem", "SKIP_REASONS", "MAX_ODOMETRY_COORDINATE",
           "QUATERNION_TOLERANCE"]

#: An odometry position further than this (m) from its frame's origin is garbage: more than
#: twice round the Earth, so even a UTM-frame odometry (y about 5e6 m) stays well inside.
MAX_ODOMETRY_COORDINATE = 1e8
#: A quaternion whose norm is off 1 by more than this is not a rotation someone meant: float32
#: serialisation leaves ~1e-7, a producer that normalises leaves ~1e-15.
QUATERNION_TOLERANCE = 1e-2
#: Why a candidate is skipped, each a counter of ``LoopClosureGraph.counts``.
SKIP_REASONS = ("no_pose", "non_finite", "bad_quaternion", "too_far", "bad_fitness", "low_fitness", "rate_limited",
                "no_odometry", "same_keyframe", "expired", "inconsistent")


def pose_problem(values: Sequence[float], max_translation: float) -> str | None:
    """Why ``(x, y, z, qx, qy, qz, qw)`` is no usable pose, or None: ``non_finite`` (NaN or
    inf), ``bad_quaternion`` (zero or not of unit norm), ``too_far`` (translation beyond
    ``max_translation``)."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (7,) or not np.isfinite(v).all():
        return "non_finite"
    if abs(float(np.linalg.norm(v[3:])) - 1.0) > QUATERNION_TOLERANCE:
        return "bad_quaternion"
    with np.errstate(over="ignore"):  # 1e308 squared: inf, as far as anything goes
        if float(np.linalg.norm(v[:3])) > max_translation:
            return "too_far"
    return None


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

    Nothing a message carries can stop it; what it cannot use is skipped and counted in
    ``counts`` (``last_skip`` says the newest reason in words). Odometry: non-finite values, a
    quaternion that is not a rotation or a position beyond ``MAX_ODOMETRY_COORDINATE``
    (``odometry_refused``), stamps that do not increase (``out_of_order``). Candidates, in
    this order (``SKIP_REASONS``): no pose (``no_pose``), NaN or inf in stamps or pose
    (``non_finite``), a quaternion that is not a rotation (``bad_quaternion``), a translation
    beyond ``max_loop_translation`` (``too_far``), a fitness outside [0, 1] (``bad_fitness``),
    ``low_fitness``; then more than ``max_loops_per_second`` (a token bucket
    on ``clock``, 0: no limit) of those left (``rate_limited``); stamps outside the odometry
    (``no_odometry``) or on one keyframe (``same_keyframe``); and, with ``loop_gate_chi2 >
    0``, a loop whose squared Mahalanobis distance from the current estimate
    (:meth:`PoseGraph.loop_mahalanobis`) exceeds it (``inconsistent``). A solve that fails is
    rolled back by the graph (``optimisation_failures``, the loops dropped in
    ``rolled_back``); one that cannot be rolled back leaves the last good estimate.
    The defaults here (no translation bound, no gate, no rate limit) are offline replay's, which
    solves once at the end; the node's are ``PoseGraphConfig``'s.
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
        max_loop_translation: float = math.inf,
        loop_gate_chi2: float = 0.0,
        max_loops_per_second: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if keyframe_distance <= 0 or keyframe_angle <= 0 or keyframe_interval < 0:
            raise ValueError("keyframe_distance and keyframe_angle must be positive, keyframe_interval >= 0")
        if not 0.0 <= min_fitness <= 1.0 or max_loops_per_query < 1 or max_pending < 1 or recent_odometry < 2:
            raise ValueError("need min_fitness in [0, 1], max_loops_per_query >= 1, max_pending >= 1, recent_odometry >= 2")
        if not max_loop_translation > 0 or not loop_gate_chi2 >= 0 or not max_loops_per_second >= 0:
            raise ValueError("need max_loop_translation > 0, loop_gate_chi2 >= 0 and max_loops_per_second >= 0")
        self.graph = graph if graph is not None else PoseGraph(incremental=True)
        self.keyframe_distance = float(keyframe_distance)
        self.keyframe_angle = float(keyframe_angle)
        self.keyframe_interval = float(keyframe_interval)
        self.min_fitness = float(min_fitness)
        self.max_loops_per_query = int(max_loops_per_query)
        self.max_pending = int(max_pending)
        self.max_loop_translation = float(max_loop_translation)
        self.loop_gate_chi2 = float(loop_gate_chi2)
        self.max_loops_per_second = float(max_loops_per_second)
        self._clock = clock
        # Token bucket: a second's worth of loops may come at once, then one per 1/rate s.
        self._burst = max(1.0, self.max_loops_per_second)
        self._tokens = self._burst
        self._tokens_at = clock()
        self._recent: deque[tuple[float, np.ndarray]] = deque(maxlen=int(recent_odometry))
        self._kf_stamps: list[float] = []
        self._kf_odom: list[np.ndarray] = []
        self._pending: list[tuple[float, float, np.ndarray]] = []
        self.counts: dict[str, int] = dict.fromkeys(
            ("odometry", "odometry_refused", "out_of_order", "keyframes", "candidates", "loops", *SKIP_REASONS,
             "optimisation_failures", "rolled_back"),
            0,
        )
        self.last_skip = ""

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

    def _skip(self, reason: str, text: str) -> None:
        self.counts[reason] += 1
        self.last_skip = text

    def add_odometry_xyzquat(self, stamp: float, values: Sequence[float]) -> int | None:
        """``add_odometry`` from a position and a quaternion ``(x, y, z, qx, qy, qz, qw)`` as a
        message carries them: refused (``odometry_refused``) unless finite, within
        ``MAX_ODOMETRY_COORDINATE`` and with a unit quaternion."""
        problem = pose_problem(values, MAX_ODOMETRY_COORDINATE)
        if problem is not None:
            self._skip("odometry_refused", f"odometry refused ({problem}): {[float(v) for v in values]}")
            return None
        return self.add_odometry(stamp, pose_from_xyzquat(*(float(v) for v in values)))

    def add_odometry(self, stamp: float, pose: np.ndarray) -> int | None:
        """Add one odometry sample; returns the new keyframe's key when it became one (None
        for an ordinary sample and for a refused one, counted)."""
        try:
            stamp = float(stamp)
            T = _check_pose(pose, "odometry pose")
        except (TypeError, ValueError) as err:
            self._skip("odometry_refused", f"odometry refused: {err}")
            return None
        if not math.isfinite(stamp) or float(np.abs(T[:3, 3]).max()) > MAX_ODOMETRY_COORDINATE:
            self._skip("odometry_refused", f"odometry refused: stamp {stamp}, position {T[:3, 3].tolist()}")
            return None
        if self._recent and stamp <= self._recent[-1][0]:
            self._skip("out_of_order", f"odometry stamp {stamp:.3f} s not after {self._recent[-1][0]:.3f} s")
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
        if np.linalg.norm(rel[:3, 3]) >= self.keyframe_distance or rotation_angle(rel) >= self.keyframe_angle:
            return True
        return self.keyframe_interval > 0 and stamp - self._kf_stamps[-1] >= self.keyframe_interval

    def candidate_problem(self, c: Any) -> str | None:
        """Why candidate ``c`` cannot be a loop before any lookup (a ``SKIP_REASONS`` key), or None."""
        pose = [c.x, c.y, c.z, c.qx, c.qy, c.qz, c.qw]
        if all(math.isnan(v) for v in pose):
            return "no_pose"  # not estimated (an unverified candidate)
        if not (math.isfinite(c.query_stamp) and math.isfinite(c.match_stamp)):
            return "non_finite"
        problem = pose_problem(pose, self.max_loop_translation)
        if problem is not None:
            return problem
        if not math.isnan(c.fitness) and not 0.0 <= c.fitness <= 1.0:
            return "bad_fitness"
        if self.min_fitness > 0 and not (c.fitness >= self.min_fitness):  # NaN fails
            return "low_fitness"
        return None

    def _take_token(self) -> bool:
        if self.max_loops_per_second <= 0:
            return True
        now = self._clock()
        self._tokens = min(self._burst, self._tokens + max(0.0, now - self._tokens_at) * self.max_loops_per_second)
        self._tokens_at = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def add_candidates(self, candidates: Sequence[Any]) -> int:
        """Add the candidates of one message (``LoopCandidate``s, best first); returns loops added.

        Candidates whose query stamp is newer than the newest odometry wait (see the class).
        """
        usable = []
        for c in candidates:
            self.counts["candidates"] += 1
            try:
                problem = self.candidate_problem(c)
            except (TypeError, ValueError):  # not numbers at all
                problem = "non_finite"
            if problem is not None:
                self._skip(problem, f"loop candidate skipped ({problem}): {c}")
            elif not self._take_token():
                self._skip("rate_limited", f"loop candidate skipped (rate_limited): more than {self.max_loops_per_second:g} a second")
            else:
                usable.append((float(c.query_stamp), float(c.match_stamp), c.transform()))
            if len(usable) == self.max_loops_per_query:
                break
        added = 0
        newest = self.newest_stamp
        for tq, tm, T in usable:
            if newest is None or tq > newest:
                self._pending.append((tq, tm, T))
                if len(self._pending) > self.max_pending:  # odometry stopped or a clock problem
                    del self._pending[0]
                    self._skip("expired", f"loop candidate dropped (expired): more than {self.max_pending} wait for odometry")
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
            self._skip("no_odometry", f"loop candidate skipped (no_odometry): stamps {tq:.3f}, {tm:.3f} s outside the odometry")
            return 0
        kq, km = self.nearest_keyframe(tq), self.nearest_keyframe(tm)
        if kq == km:
            self._skip("same_keyframe", f"loop candidate skipped (same_keyframe): stamps {tq:.3f}, {tm:.3f} s on one keyframe")
            return 0
        T = np.linalg.inv(self._kf_odom[km]) @ om @ T_mq @ np.linalg.inv(oq) @ self._kf_odom[kq]
        if self.loop_gate_chi2 > 0:
            d2 = self.graph.loop_mahalanobis(kq, km, T)
            self._sync_graph_counts()
            if d2 > self.loop_gate_chi2:  # NaN (no covariance) passes: the kernel and rollback remain
                self._skip("inconsistent", f"loop {kq} -> {km} skipped (inconsistent): squared Mahalanobis distance {d2:.1f} from "
                           f"the graph's estimate, over loop_gate_chi2 {self.loop_gate_chi2:g}")
                return 0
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
                    or rotation_angle(rel) > self.keyframe_angle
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
        """Optimise the graph; a failure it cannot roll back leaves the last good estimate (counted)."""
        self._guarded(self.graph.optimize)

    def update(self) -> None:
        """The cheap per-keyframe step (``PoseGraph.update``), guarded as ``optimize``."""
        self._guarded(self.graph.update)

    def _guarded(self, step: Callable[[], None]) -> None:
        try:
            step()
        except PoseGraphError as err:
            self.last_skip = str(err)
        self._sync_graph_counts()

    def _sync_graph_counts(self) -> None:
        before = self.counts["optimisation_failures"]
        self.counts["optimisation_failures"] = self.graph.failures
        self.counts["rolled_back"] = len(self.graph.rolled_back)
        if self.graph.failures > before:
            self.last_skip = f"pose graph optimisation failed, rolled back: {self.graph.last_failure}"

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
