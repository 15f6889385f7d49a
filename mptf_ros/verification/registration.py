"""GICP registration of two keyframe clouds, the engine of loop-candidate verification.

:class:`Registrar` holds the settings and registers one prepared cloud onto another, coarse to
fine: a start (the signature yaw, or a bird's-eye overlay: :func:`bev_shift`), GICP on clouds
of ``COARSE_SCALE`` times the voxel (rejected early when its fitness stays low), then the fine
GICP, whose fitness, Hessian constraint (:func:`translation_constraint`) and distance decide.
:class:`~mptf_ros.verification.Verifier` adds the keyframe clouds to register against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mptf_ros.config import VerificationConfig as _DEFAULTS
from mptf_ros.poses import invert, yaw_matrix, yaw_of

__all__ = [
    "Registrar",
    "registration_covariance",
    "PreparedCloud",
    "VerificationError",
    "VerificationResult",
    "REASONS",
    "bev_shift",
    "bev_shifts",
    "translation_constraint",
]

#: Why a check ended the way it did (``VerificationResult.reason``).
REASONS = ("accepted", "low_fitness", "early_reject", "degenerate", "too_few_points", "too_far")

#: Bytes a prepared cloud costs per point in small_gicp (4 + 16 doubles) plus its KD-tree.
PREPARED_BYTES_PER_POINT = 192


class VerificationError(RuntimeError):
    """A verification step could not run (e.g. an unknown keyframe or a failed registration)."""


@dataclass(frozen=True)
class VerificationResult:
    """Outcome of one check: ``T`` (4x4, T_match_query), ``fitness`` in [0, 1], ``accepted``,
    ``reason`` (one of :data:`REASONS`), GICP ``iterations``, ``constraint`` (the weakest
    translation direction of the Hessian per inlier; NaN where not computed) and, when
    accepted, ``covariance``: 6x6 of the query pose in the query frame, order x, y, z, roll,
    pitch, yaw (:func:`registration_covariance`)."""

    T: np.ndarray
    fitness: float
    accepted: bool
    reason: str = "accepted"
    iterations: int = 0
    constraint: float = math.nan
    covariance: np.ndarray | None = None

    @property
    def yaw(self) -> float:
        """Yaw (rad) of ``T``: the rotation about z that takes the query onto the match."""
        return yaw_of(self.T)


# --------------------------------------------------------------------------- GICP

#: GICP stops when an iteration moves less than this (1 cm, 0.2 degrees): ample for a loop
#: factor, and half the iterations of small_gicp's defaults (1 mm, 0.1 degrees).
TRANSLATION_EPSILON = 0.01
ROTATION_EPSILON = math.radians(0.2)
#: The coarse level: voxels, correspondence and inlier distances this many times the fine ones.
COARSE_SCALE = 3.0
#: GICP iterations per call into small_gicp (it keeps the GIL for the whole call).
GIL_CHUNK_ITERATIONS = 1
#: Points of the source cloud the fitness is measured on, at least (every n-th point).
FITNESS_SAMPLE = 1500
#: The same for choosing between GICP starts: only which start is best matters.
START_SAMPLE = 400


@dataclass(frozen=True)
class _Registration:
    """What a GICP run gives: ``T_target_source``, the iterations it took, the Hessian and
    the inlier count of its last linearisation."""

    T_target_source: np.ndarray
    iterations: int
    H: np.ndarray
    num_inliers: int
    error: float = math.nan


class _Level:
    """One resolution of a prepared cloud: small_gicp points with covariances and a KD-tree."""

    __slots__ = ("points", "cloud", "tree")

    def __init__(self, points: np.ndarray, cloud: Any, tree: Any) -> None:
        self.points, self.cloud, self.tree = points, cloud, tree

    def __len__(self) -> int:
        return int(self.points.shape[0])


class PreparedCloud:
    """A keyframe cloud ready for GICP at two resolutions: ``fine`` (the voxel size) and
    ``coarse`` (three times it), each with covariances and a KD-tree."""

    __slots__ = ("fine", "coarse")

    def __init__(self, fine: _Level, coarse: _Level) -> None:
        self.fine, self.coarse = fine, coarse

    def __len__(self) -> int:
        return len(self.fine)

    @property
    def points(self) -> np.ndarray:
        return self.fine.points

    @property
    def nbytes(self) -> int:
        return (len(self.fine) + len(self.coarse)) * PREPARED_BYTES_PER_POINT


class Registrar:
    """The GICP checks of :class:`~mptf_ros.verification.Verifier` with their settings (see
    there); ``prepare(points)`` makes a :class:`PreparedCloud` of downsampled points."""

    def __init__(
        self,
        inlier_distance: float = _DEFAULTS.inlier_distance,
        min_fitness: float = _DEFAULTS.min_fitness,
        voxel_size: float = _DEFAULTS.voxel_size,
        min_constraint: float = _DEFAULTS.min_constraint,
        coarse_iterations: int = _DEFAULTS.coarse_iterations,
        coarse_min_fitness: float = _DEFAULTS.coarse_min_fitness,
        fine_iterations: int = _DEFAULTS.fine_iterations,
        max_correspondence_distance: float = 1.0,
        num_neighbors: int = 10,
        num_threads: int = 1,
        search_radius: float = 0.0,
        search_step: float = 4.0,
        start_hypotheses: bool = _DEFAULTS.start_hypotheses,
        yaw_search: bool = _DEFAULTS.yaw_search,
        max_translation: float = _DEFAULTS.max_translation,
        fitness_both_ways: bool = False,
    ) -> None:
        finite = (inlier_distance, voxel_size, max_correspondence_distance, coarse_min_fitness, min_constraint,
                  max_translation)
        if not all(math.isfinite(v) for v in finite):
            raise ValueError("verification distances, fitness and max_translation must be finite numbers")
        if inlier_distance <= 0 or voxel_size <= 0 or max_correspondence_distance <= 0:
            raise ValueError("inlier_distance, voxel_size and max_correspondence_distance must be positive")
        if not 0.0 <= min_fitness <= 1.0 or not 0.0 <= coarse_min_fitness <= 1.0:
            raise ValueError(f"min_fitness and coarse_min_fitness must lie in [0, 1], got {min_fitness}, {coarse_min_fitness}")
        if coarse_iterations < 0 or fine_iterations < 1 or num_neighbors < 5 or num_threads < 1:
            raise ValueError("need coarse_iterations >= 0, fine_iterations >= 1, num_neighbors >= 5, num_threads >= 1")
        if min_constraint < 0 or max_translation < 0:
            raise ValueError(f"need min_constraint >= 0 and max_translation >= 0, got {min_constraint}, {max_translation}")
        if search_radius < 0 or search_step <= 0:
            raise ValueError(f"need search_radius >= 0 and search_step > 0, got {search_radius}, {search_step}")
        self.inlier_distance = float(inlier_distance)
        self.min_fitness = float(min_fitness)
        self.voxel_size = float(voxel_size)
        self.min_constraint = float(min_constraint)
        self.coarse_iterations = int(coarse_iterations)
        self.coarse_min_fitness = float(coarse_min_fitness)
        self.fine_iterations = int(fine_iterations)
        self.max_correspondence_distance = float(max_correspondence_distance)
        self.num_neighbors = int(num_neighbors)
        self.num_threads = int(num_threads)
        self.search_radius = float(search_radius)
        self.search_step = float(search_step)
        self.start_hypotheses = bool(start_hypotheses)
        self.yaw_search = bool(yaw_search)
        self.max_translation = float(max_translation)
        #: the fitness is the better of the two directions (query onto match, match onto query):
        #: for clouds of two sensors, where the denser one's points between the other's rings
        #: find no neighbour however right the registration (see :meth:`_overlap`)
        self.fitness_both_ways = bool(fitness_both_ways)

    def prepare(self, points: np.ndarray) -> PreparedCloud:
        """Both resolutions of already downsampled ``points``, with covariances and KD-trees
        (the expensive step of a check: done once per keyframe while it stays cached)."""
        import small_gicp

        fine = np.ascontiguousarray(points, dtype=np.float64)
        coarse = fine
        if len(fine):
            coarse = np.asarray(small_gicp.voxelgrid_sampling(fine, COARSE_SCALE * self.voxel_size).points())[:, :3]
        return PreparedCloud(self._level(fine), self._level(np.ascontiguousarray(coarse)))

    def _level(self, pts: np.ndarray) -> _Level:
        import small_gicp

        cloud = small_gicp.PointCloud(pts)
        tree = small_gicp.KdTree(cloud, num_threads=self.num_threads)
        if len(pts) >= self.num_neighbors:
            small_gicp.estimate_covariances(cloud, tree, self.num_neighbors, self.num_threads)
        return _Level(pts, cloud, tree)

    def register(self, query_down: np.ndarray, match_down: np.ndarray, yaw0: float = 0.0) -> tuple[np.ndarray, float]:
        """GICP of two already downsampled clouds from ``Rz(yaw0)``: ``(T_match_query, fitness)``
        (the fitness whatever the acceptance rules say; see :meth:`check` for those)."""
        result = self._align(self.prepare(query_down), self.prepare(match_down), yaw0, reject=False)
        return result.T, result.fitness

    def _align(self, source: PreparedCloud, target: PreparedCloud, yaw0: float, reject: bool = True,
               yaw_search: bool | None = None, prior: np.ndarray | None = None) -> VerificationResult:
        """Coarse, then fine GICP from ``Rz(yaw0)``; fitness and constraint. ``reject=False``:
        the whole registration whatever the coarse fitness; ``yaw_search`` None: as configured.
        ``prior``: a predicted ``T_match_query`` (a localised robot's pose carried forward)
        tried first; when its coarse fitness reaches ``coarse_min_fitness`` the fine GICP
        starts there, with no start search, else the check goes on as without it."""
        yaw_search = self.yaw_search if yaw_search is None else yaw_search
        if not math.isfinite(yaw0):
            raise ValueError(f"yaw0 must be finite, got {yaw0}")
        init = yaw_matrix(yaw0)
        if len(source) < self.num_neighbors or len(target) < self.num_neighbors:
            # Too few points to estimate covariances: nothing to verify, never accept.
            return VerificationResult(init, 0.0, False, "too_few_points")
        iterations = 0
        coarse = len(source.coarse) >= self.num_neighbors and len(target.coarse) >= self.num_neighbors
        if prior is not None and coarse and self.coarse_iterations > 0:
            prior = np.asarray(prior, dtype=np.float64)
            if prior.shape != (4, 4) or not np.all(np.isfinite(prior)):
                raise ValueError(f"prior must be a finite 4x4 pose, got shape {prior.shape}")
            T, fitness, iterations = self._coarse(source, target, prior)
            if fitness >= self.coarse_min_fitness:
                return self._fine(source, target, T, iterations)
        if coarse and self.search_radius > 0:
            init = self._search_start(source.coarse, target.coarse, init)
        if coarse and self.start_hypotheses:
            init = self._best_start(source, target, init)
        if coarse and self.coarse_iterations > 0:
            T, fitness, n = self._coarse(source, target, init)
            iterations += n
            if yaw_search and fitness < self.coarse_min_fitness:
                # Out of reach from the signature's yaw: search the yaw, then register again.
                T2, fitness2, n = self._coarse(source, target, self._best_start(source, target, init, YAW_SEARCH_STEPS))
                iterations += n
                if fitness2 > fitness:
                    T, fitness = T2, fitness2
            if reject and fitness < self.coarse_min_fitness:
                return VerificationResult(T, fitness, False, "early_reject", iterations)
            if fitness >= 0.0:
                init = T
        return self._fine(source, target, init, iterations)

    def _fine(self, source: PreparedCloud, target: PreparedCloud, init: np.ndarray, iterations: int) -> VerificationResult:
        """The fine GICP from ``init`` and the acceptance rules (``iterations``: spent so far)."""
        result = self._gicp(source.fine, target.fine, init, 1.0, self.fine_iterations)
        iterations += int(result.iterations)
        T = np.asarray(result.T_target_source, dtype=np.float64)
        if not np.all(np.isfinite(T)):
            return VerificationResult(init, 0.0, False, "low_fitness", iterations)
        fitness = self._overlap(source.fine, target.fine, T, 1.0)
        if fitness < self.min_fitness:
            return VerificationResult(T, fitness, False, "low_fitness", iterations)
        constraint = translation_constraint(np.asarray(result.H), int(result.num_inliers))
        if constraint < self.min_constraint:
            return VerificationResult(T, fitness, False, "degenerate", iterations, constraint)
        if self.max_translation > 0 and float(np.linalg.norm(T[:3, 3])) > self.max_translation:
            # Registered right, perhaps, but not the same place by the loop radius.
            return VerificationResult(T, fitness, False, "too_far", iterations, constraint)
        return VerificationResult(T, fitness, True, "accepted", iterations, constraint,
                                  registration_covariance(np.asarray(result.H), result.error, result.num_inliers))

    def _coarse(self, source: PreparedCloud, target: PreparedCloud, init: np.ndarray) -> tuple[np.ndarray, float, int]:
        """Coarse GICP from ``init``: the pose, its coarse fitness (-1 when GICP diverged) and
        the iterations."""
        result = self._gicp(source.coarse, target.coarse, init, COARSE_SCALE, self.coarse_iterations)
        T = np.asarray(result.T_target_source, dtype=np.float64)
        if not np.all(np.isfinite(T)):
            return init, -1.0, int(result.iterations)
        return T, self._overlap(source.coarse, target.coarse, T, COARSE_SCALE), int(result.iterations)

    def _gicp(self, source: _Level, target: _Level, init: np.ndarray, scale: float, iterations: int) -> Any:
        """GICP for at most ``iterations``, run in short calls from where the last one stopped:
        small_gicp holds the GIL while it aligns, and the node's describe thread and executor
        must not wait a whole registration for it (the GIL passes on between calls)."""
        import small_gicp

        done, T = 0, init
        while True:
            step = min(GIL_CHUNK_ITERATIONS, iterations - done)
            try:
                result = small_gicp.align(
                    target.cloud,
                    source.cloud,
                    target.tree,
                    init_T_target_source=T,
                    registration_type="GICP",
                    max_correspondence_distance=self.max_correspondence_distance * scale,
                    num_threads=self.num_threads,
                    max_iterations=step,
                    translation_epsilon=TRANSLATION_EPSILON,
                    rotation_epsilon=ROTATION_EPSILON,
                )
            except RuntimeError as err:
                raise VerificationError(f"GICP failed: {err}") from err
            done += int(result.iterations) if result.converged else step
            T = np.asarray(result.T_target_source, dtype=np.float64)
            if result.converged or done >= iterations or not np.all(np.isfinite(T)):
                return _Registration(T, done, np.asarray(result.H), int(result.num_inliers), float(result.error))

    def set_fitness_both_ways(self, on: bool) -> None:
        """Measure the fitness both ways from now on (``fitness_both_ways``): the map's clouds
        come from another sensor than the queries."""
        self.fitness_both_ways = bool(on)

    def _overlap(self, source: _Level, target: _Level, T: np.ndarray, scale: float) -> float:
        """The fitness of a registration: :meth:`_fitness` of ``source`` onto ``target``, or
        with ``fitness_both_ways`` the better of that and of ``target`` onto ``source``. A
        64-beam scan registered right onto a 32-beam one has many of its ground points between
        the other's rings, and fails ``min_fitness``; the 32-beam points find their neighbours
        among the 64-beam ones. A wrong registration overlaps neither way."""
        fitness = self._fitness(source, target, T, scale)
        if self.fitness_both_ways:
            fitness = max(fitness, self._fitness(target, source, invert(T), scale))
        return fitness

    def _fitness(self, source: _Level, target: _Level, T: np.ndarray, scale: float,
                 sample: int | None = None) -> float:
        """Share of ``source`` points within ``inlier_distance * scale`` of a target point."""
        points = source.points
        sample = sample or FITNESS_SAMPLE
        if len(points) >= 2 * sample:
            # Every n-th point: a share estimated from thousands of points is as good, at a
            # fraction of the nearest-neighbour searches.
            points = points[:: len(points) // sample]
        moved = points @ T[:3, :3].T + T[:3, 3]
        _, sq_dist = target.tree.batch_nearest_neighbor_search(moved, num_threads=self.num_threads)
        return float(np.mean(np.asarray(sq_dist) <= (self.inlier_distance * scale) ** 2))

    def _best_start(self, source: PreparedCloud, target: PreparedCloud, init: np.ndarray, yaws: int = 2) -> np.ndarray:
        """The start the coarse GICP converges from best: ``init`` (the signature yaw, no
        translation), or that yaw or its opposite with the translation that best overlays the
        two clouds' bird's-eye occupancy (:func:`bev_shift`); the highest coarse fitness wins.
        Scans several metres apart, or from the other lane driving the other way (where the
        signatures' yaw is often off by half a turn), are out of GICP's reach from zero
        translation; the fitness and constraint rules decide on the result as ever. ``yaws``
        > 2: the yaw too is searched, in that many steps from ``init``'s (``yaw_search``)."""
        turns = [init @ yaw_matrix(2.0 * math.pi * turn / yaws) for turn in range(yaws)]
        shifts = bev_shifts([source.coarse.points @ T[:3, :3].T for T in turns], target.coarse.points)
        starts = [init] if yaws == 2 else []
        for T, shift in zip(turns, shifts):
            if shift is not None:
                T[:2, 3] = shift
                starts.append(T)
        if not starts:
            return init
        fitness = [self._fitness(source.coarse, target.coarse, T, COARSE_SCALE, START_SAMPLE) for T in starts]
        return starts[int(np.argmax(fitness))]

    def _search_start(self, source: _Level, target: _Level, init: np.ndarray) -> np.ndarray:
        """The best coarse alignment over a grid of initial translations (the yaw of ``init``
        kept): a start for candidates further apart than GICP converges from."""
        n = int(self.search_radius // self.search_step)
        offsets = [
            (i * self.search_step, j * self.search_step)
            for i in range(-n, n + 1)
            for j in range(-n, n + 1)
            if math.hypot(i, j) * self.search_step <= self.search_radius + 1e-9
        ]
        best, best_fitness = init, -1.0
        for dx, dy in offsets:
            start = init.copy()
            start[:2, 3] += (dx, dy)
            result = self._gicp(source, target, start, COARSE_SCALE, max(self.coarse_iterations, 1))
            T = np.asarray(result.T_target_source, dtype=np.float64)
            if not np.all(np.isfinite(T)):
                continue
            fitness = self._fitness(source, target, T, COARSE_SCALE)
            if fitness > best_fitness:
                best, best_fitness = T, fitness
        return best


#: Yaw steps of ``yaw_search``: 10 degrees, so the nearest step is within 5 degrees of the truth; with
#: 30-degree steps a scan 9 m away driven the other way was often 10-15 degrees off, beyond
#: what the coarse GICP pulls in at that distance.
YAW_SEARCH_STEPS = 36
#: Bird's-eye grid of :func:`bev_shift`: cell (m), half width (m), largest shift sought (m).
BEV_SHIFT_CELL, BEV_SHIFT_HALF, BEV_SHIFT_MAX = 1.0, 48.0, 12.0


def _occupancy(xy: np.ndarray, n: int) -> np.ndarray:
    ij = np.floor((xy + BEV_SHIFT_HALF) / BEV_SHIFT_CELL).astype(np.int64)
    ok = np.all((ij >= 0) & (ij < n), axis=1)
    grid = np.bincount(ij[ok, 0] * n + ij[ok, 1], minlength=n * n).reshape(n, n).astype(np.float64)
    # Capped counts: dense returns near the sensor must not outweigh the walls further out.
    np.minimum(grid, 3.0, out=grid)
    return grid - grid.mean()


def bev_shift(source_xyz: np.ndarray, target_xyz: np.ndarray) -> np.ndarray | None:
    """The horizontal translation (m, within ``BEV_SHIFT_MAX``) that best overlays the
    bird's-eye occupancy of ``source_xyz`` on ``target_xyz`` (FFT cross-correlation on a
    ``BEV_SHIFT_CELL`` grid): the start of a registration whose rotation is already right.
    None for clouds too small to say."""
    return bev_shifts([source_xyz], target_xyz)[0]


def bev_shifts(sources: list[np.ndarray], target_xyz: np.ndarray) -> list[np.ndarray | None]:
    """:func:`bev_shift` of each source onto one target, whose spectrum is computed once."""
    if len(target_xyz) < 10:
        return [None] * len(sources)
    n = int(round(2 * BEV_SHIFT_HALF / BEV_SHIFT_CELL))
    k = int(BEV_SHIFT_MAX / BEV_SHIFT_CELL)
    size = 1 << int(math.ceil(math.log2(n + k + 1)))  # padding: shifts up to k never wrap
    target = np.fft.rfft2(_occupancy(target_xyz[:, :2], n), (size, size))
    out: list[np.ndarray | None] = []
    for source_xyz in sources:
        if len(source_xyz) < 10:
            out.append(None)
            continue
        source = np.fft.rfft2(_occupancy(source_xyz[:, :2], n), (size, size))
        corr = np.fft.irfft2(target * np.conj(source), (size, size))
        window = np.roll(np.roll(corr, k, axis=0), k, axis=1)[: 2 * k + 1, : 2 * k + 1]  # shifts -k..k
        i, j = np.unravel_index(int(np.argmax(window)), window.shape)
        out.append(np.array([(i - k) * BEV_SHIFT_CELL, (j - k) * BEV_SHIFT_CELL]))
    return out


#: Floors of the registration covariance: one standard deviation of (0.05 m, 0.5 degree) at
#: least, so a registration of thousands of points never claims millimetres (its residuals
#: are not independent, and the scan itself is only as exact as the sensor).
COVARIANCE_FLOOR_M = 0.05
COVARIANCE_FLOOR_RAD = math.radians(0.5)


def registration_covariance(H: np.ndarray, error: float, inliers: int) -> np.ndarray:
    """Covariance (6x6, x y z roll pitch yaw, the query frame) of a GICP registration: the
    inverse of its Gauss-Newton Hessian ``H`` (small_gicp's order: rotation, then
    translation), scaled by the residual variance (``2 * error / (inliers - 6)``, small_gicp's
    error being half the sum of squared Mahalanobis residuals) and floored at
    :data:`COVARIANCE_FLOOR_M` / :data:`COVARIANCE_FLOOR_RAD`; finite and positive definite by
    construction (the floor alone when ``H`` is singular)."""
    floor = np.diag([COVARIANCE_FLOOR_M ** 2] * 3 + [COVARIANCE_FLOOR_RAD ** 2] * 3)
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (6, 6) or not np.all(np.isfinite(H)) or not math.isfinite(error) or inliers <= 6:
        return floor
    try:
        cov_rt = np.linalg.inv(0.5 * (H + H.T)) * (2.0 * float(error) / (inliers - 6))
    except np.linalg.LinAlgError:
        return floor
    order = [3, 4, 5, 0, 1, 2]  # translation first, as ROS PoseWithCovariance
    cov = cov_rt[np.ix_(order, order)]
    cov = 0.5 * (cov + cov.T)
    if not np.all(np.isfinite(cov)) or np.linalg.eigvalsh(cov)[0] < 0:
        return floor
    return cov + floor


def translation_constraint(H: np.ndarray, inliers: int) -> float:
    """How well a registration pins the translation down: the smallest eigenvalue of the
    translation block of the GICP Hessian (the rotation marginalised out: its Schur
    complement), per inlier. Small when the scene slides along some direction (a straight
    street of walls and ground, a tunnel); 0 without inliers."""
    if inliers <= 0 or H.shape != (6, 6) or not np.all(np.isfinite(H)):
        return 0.0
    Hrr, Hrt, Htt = H[:3, :3], H[:3, 3:], H[3:, 3:]
    try:
        schur = Htt - Hrt.T @ np.linalg.solve(Hrr, Hrt)
    except np.linalg.LinAlgError:
        return 0.0
    return max(0.0, float(np.linalg.eigvalsh(0.5 * (schur + schur.T))[0])) / inliers
