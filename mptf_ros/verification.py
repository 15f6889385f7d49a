"""Geometric verification of loop candidates: relative yaw from azimuth signatures, then GICP.

A descriptor match only says "these places look alike". Before a candidate reaches the pose
graph it is checked here:

1. ``azimuth_signature`` keeps one byte per azimuth column (the mean horizontal range of the
   column, quantised to 0..255 over ``[0, max_range]``), small enough to live in the descriptor
   database. ``yaw_from_signatures`` finds the circular shift between two signatures with an
   FFT cross-correlation and refines the peak to a fraction of a column (parabola through the
   peak and its two neighbours).
2. ``refine`` / ``Verifier.verify`` register the voxel-downsampled query cloud onto the match
   cloud with small_gicp (GICP), starting from that yaw and zero translation, and score the
   result by its *fitness*: the share of query points with a match point within
   ``inlier_distance`` after registration. A candidate is accepted when the fitness reaches
   ``min_fitness``.

Conventions (SPEC 3 and 6): the yaw is the rotation that takes the query scan onto the match
scan (``match ~= Rz(yaw) @ query`` for a pure rotation); ``T_match_query`` maps query points
into the match frame. Rotating a cloud by +theta moves its columns by ``-theta * W / 2pi``.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.projection import SensorConfig, _columns

__all__ = [
    "VerificationError",
    "VerificationResult",
    "Verifier",
    "azimuth_signature",
    "yaw_from_signatures",
    "relative_yaw",
    "refine",
    "yaw_matrix",
]


class VerificationError(RuntimeError):
    """A verification step could not run (e.g. an unknown keyframe or a failed registration)."""


@dataclass(frozen=True)
class VerificationResult:
    """Outcome of one check: ``T`` (4x4, T_match_query), ``fitness`` in [0, 1], ``accepted``."""

    T: np.ndarray
    fitness: float
    accepted: bool

    @property
    def yaw(self) -> float:
        """Yaw (rad) of ``T``: the rotation about z that takes the query onto the match."""
        return math.atan2(float(self.T[1, 0]), float(self.T[0, 0]))


def _check_xyz(xyz: np.ndarray, name: str = "xyz") -> np.ndarray:
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name} must be an (N, 3) array of points, got shape {arr.shape}")
    return arr[:, :3]


def _wrap(angle: float) -> float:
    """``angle`` wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_matrix(yaw: float) -> np.ndarray:
    """4x4 homogeneous rotation by ``yaw`` radians about z."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


# --------------------------------------------------------------------------- yaw


def azimuth_signature(
    xyz: np.ndarray, cfg: SensorConfig, width: int | None = None, statistic: str = "mean"
) -> np.ndarray:
    """One byte per azimuth column: the column's mean (or max) horizontal range, ``(W,) uint8``.

    Columns follow SPEC 3 (``projection.azimuth_columns``) with ``W = width`` (default
    ``cfg.width``); points outside ``[min_range, max_range)`` are ignored; an empty column is 0.
    The range is quantised linearly, 255 = ``cfg.max_range``.
    """
    pts = _check_xyz(xyz)
    w = cfg.width if width is None else int(width)
    if w <= 0:
        raise ValueError(f"signature width must be positive, got {w}")
    if statistic not in ("mean", "max"):
        raise ValueError(f"statistic must be 'mean' or 'max', got {statistic!r}")
    # float32 is ample for one byte per column, and numpy's float32 maths is vectorised.
    x, y, z = (np.ascontiguousarray(pts[:, i], dtype=np.float32) for i in range(3))
    rho2 = x * x
    rho2 += y * y
    r2 = z * z
    r2 += rho2
    with np.errstate(invalid="ignore"):
        keep = (r2 >= np.float32(cfg.min_range) ** 2) & (rho2 < np.float32(cfg.max_range) ** 2)
    keep = np.flatnonzero(keep)  # NaN coordinates fail both comparisons
    rho = np.sqrt(rho2[keep]).astype(np.float64)
    u = _columns(x[keep], y[keep], w).astype(np.intp)
    if statistic == "mean":
        count = np.bincount(u, minlength=w)
        sig = np.bincount(u, weights=rho, minlength=w) / np.maximum(count, 1)
    else:
        sig = np.zeros(w)
        np.maximum.at(sig, u, rho)
    return np.clip(np.rint(sig * (255.0 / cfg.max_range)), 0, 255).astype(np.uint8)


def yaw_from_signatures(sig_query: np.ndarray, sig_match: np.ndarray) -> float:
    """Yaw (rad, in [-pi, pi)) taking the query scan onto the match scan, from two signatures.

    The signatures are centred and circularly cross-correlated with an FFT; the best shift k
    satisfies ``sig_match[u] ~= sig_query[u + k]``, i.e. the match is the query rotated by
    ``+k * 2pi / W``. The peak is refined by a parabola through its neighbours.
    """
    q = np.asarray(sig_query, dtype=np.float64)
    m = np.asarray(sig_match, dtype=np.float64)
    if q.ndim != 1 or q.shape != m.shape or q.size < 3:
        raise ValueError(f"signatures must be 1-D of the same length >= 3, got {q.shape} and {m.shape}")
    w = q.size
    q = q - q.mean()
    m = m - m.mean()
    corr = np.fft.irfft(np.conj(np.fft.rfft(m)) * np.fft.rfft(q), n=w)
    k = int(np.argmax(corr))
    left, mid, right = corr[(k - 1) % w], corr[k], corr[(k + 1) % w]
    denom = left - 2.0 * mid + right
    delta = 0.5 * (left - right) / denom if denom < 0 else 0.0
    return _wrap((k + delta) * 2.0 * math.pi / w)


def relative_yaw(
    xyz_query: np.ndarray, xyz_match: np.ndarray, cfg: SensorConfig, width: int | None = None
) -> float:
    """Yaw (rad) that rotates the query scan onto the match scan (``match ~= Rz(yaw) @ query``).

    Both scans are reduced to ``azimuth_signature`` (``width`` columns, default ``cfg.width``)
    and compared with ``yaw_from_signatures``.
    """
    return yaw_from_signatures(
        azimuth_signature(xyz_query, cfg, width), azimuth_signature(xyz_match, cfg, width)
    )


# --------------------------------------------------------------------------- GICP


class Verifier:
    """GICP verification of loop candidates against stored, downsampled keyframe clouds.

    Keyframe clouds are voxel-downsampled on ``add_cloud``; the newest
    ``max_clouds_in_memory`` stay in memory (least recently used go first), older ones are
    written as ``.npy`` files to ``cache_dir`` (a private temporary folder when empty, removed
    by ``close``) and read back when a candidate needs them.

    GICP starts from the candidate's yaw and zero translation, which converges for places a
    few metres apart; ``search_radius`` (m) adds a coarse search over initial translations for
    candidates up to about that far apart, at the cost of one coarse GICP per grid point.
    """

    def __init__(
        self,
        inlier_distance: float = 0.5,
        min_fitness: float = 0.5,
        voxel_size: float = 0.5,
        max_iterations: int = 50,
        max_clouds_in_memory: int = 1000,
        cache_dir: str | Path | None = None,
        max_correspondence_distance: float = 1.0,
        min_range: float = 1.0,
        max_range: float = 80.0,
        num_neighbors: int = 10,
        num_threads: int = 1,
        search_radius: float = 0.0,
        search_step: float = 4.0,
    ) -> None:
        if inlier_distance <= 0 or voxel_size <= 0 or max_correspondence_distance <= 0:
            raise ValueError("inlier_distance, voxel_size and max_correspondence_distance must be positive")
        if not 0.0 <= min_fitness <= 1.0:
            raise ValueError(f"min_fitness must lie in [0, 1], got {min_fitness}")
        if max_iterations < 1 or max_clouds_in_memory < 0 or num_neighbors < 5 or num_threads < 1:
            raise ValueError(
                "need max_iterations >= 1, max_clouds_in_memory >= 0, num_neighbors >= 5, num_threads >= 1"
            )
        if search_radius < 0 or search_step <= 0:
            raise ValueError(f"need search_radius >= 0 and search_step > 0, got {search_radius}, {search_step}")
        if not 0.0 <= min_range < max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {min_range}, {max_range}")
        self.inlier_distance = float(inlier_distance)
        self.min_fitness = float(min_fitness)
        self.voxel_size = float(voxel_size)
        self.max_iterations = int(max_iterations)
        self.max_clouds_in_memory = int(max_clouds_in_memory)
        self.max_correspondence_distance = float(max_correspondence_distance)
        self.min_range = float(min_range)
        self.max_range = float(max_range)
        self.num_neighbors = int(num_neighbors)
        self.num_threads = int(num_threads)
        self.search_radius = float(search_radius)
        self.search_step = float(search_step)
        self._cache_dir = Path(cache_dir) if cache_dir else None
        self._own_cache_dir = False
        self._memory: OrderedDict[int, np.ndarray] = OrderedDict()
        self._on_disk: dict[int, Path] = {}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Verifier:
        """Build from a dict of constructor arguments (e.g. the ``verification`` YAML section)."""
        import inspect

        known = set(inspect.signature(cls.__init__).parameters) - {"self"}
        unknown = set(config) - known
        if unknown:
            raise ValueError(f"unknown verification settings {sorted(unknown)}; known: {sorted(known)}")
        return cls(**config)

    # -- keyframe store -------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._memory) + len(self._on_disk)

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self._memory or keyframe_id in self._on_disk

    @property
    def in_memory(self) -> int:
        """Number of keyframe clouds held in memory (the rest are on disk)."""
        return len(self._memory)

    def downsample(self, xyz: np.ndarray) -> np.ndarray:
        """Points within ``[min_range, max_range)``, voxel-downsampled: ``(M, 3) float32``."""
        import small_gicp

        pts = _check_xyz(xyz).astype(np.float64)
        r = np.linalg.norm(pts, axis=1)
        pts = pts[np.isfinite(r) & (r >= self.min_range) & (r < self.max_range)]
        if len(pts) == 0:
            return np.zeros((0, 3), dtype=np.float32)
        down = small_gicp.voxelgrid_sampling(np.ascontiguousarray(pts), self.voxel_size)
        return np.asarray(down.points())[:, :3].astype(np.float32)

    def add_cloud(self, keyframe_id: int, xyz: np.ndarray) -> None:
        """Store the downsampled cloud of keyframe ``keyframe_id`` (replacing an older one)."""
        key = int(keyframe_id)
        self._forget(key)
        self._memory[key] = self.downsample(xyz)
        self._spill()

    def cloud(self, keyframe_id: int) -> np.ndarray:
        """The stored downsampled cloud of ``keyframe_id`` (read back from disk if spilled)."""
        key = int(keyframe_id)
        if key in self._memory:
            self._memory.move_to_end(key)
            return self._memory[key]
        path = self._on_disk.get(key)
        if path is None:
            raise VerificationError(f"no cloud stored for keyframe {key}")
        try:
            pts = np.load(path)
        except OSError as err:
            raise VerificationError(f"cannot read the cached cloud of keyframe {key} from {path}") from err
        if self.max_clouds_in_memory > 0:
            del self._on_disk[key]
            path.unlink(missing_ok=True)
            self._memory[key] = pts
            self._spill()
        return pts

    def close(self) -> None:
        """Drop every stored cloud; remove the cache folder when it was created here."""
        self._memory.clear()
        for path in self._on_disk.values():
            path.unlink(missing_ok=True)
        self._on_disk.clear()
        if self._own_cache_dir and self._cache_dir is not None:
            shutil.rmtree(self._cache_dir, ignore_errors=True)
            self._cache_dir, self._own_cache_dir = None, False

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass

    def _forget(self, key: int) -> None:
        self._memory.pop(key, None)
        path = self._on_disk.pop(key, None)
        if path is not None:
            path.unlink(missing_ok=True)

    def _spill(self) -> None:
        while len(self._memory) > self.max_clouds_in_memory:
            key, pts = self._memory.popitem(last=False)
            folder = self._folder()
            path = folder / f"keyframe_{key}.npy"
            try:
                np.save(path, pts)
            except OSError as err:
                raise VerificationError(f"cannot write the cloud of keyframe {key} to {folder}") from err
            self._on_disk[key] = path

    def _folder(self) -> Path:
        if self._cache_dir is None:
            self._cache_dir = Path(tempfile.mkdtemp(prefix="mptf_keyframes_"))
            self._own_cache_dir = True
        self._cache_dir.mkdir(parents=True, exist_ok=True)
        return self._cache_dir

    # -- registration ---------------------------------------------------------------------

    def verify(self, query: int | np.ndarray, match_id: int, yaw0: float = 0.0) -> VerificationResult:
        """Register ``query`` (a stored keyframe id or raw points) onto keyframe ``match_id``."""
        query_pts = self.cloud(query) if isinstance(query, (int, np.integer)) else self.downsample(query)
        T, fitness = self.register(query_pts, self.cloud(match_id), yaw0)
        return VerificationResult(T=T, fitness=fitness, accepted=fitness >= self.min_fitness)

    def register(self, query_down: np.ndarray, match_down: np.ndarray, yaw0: float = 0.0) -> tuple[np.ndarray, float]:
        """GICP of two already downsampled clouds from ``Rz(yaw0)``: ``(T_match_query, fitness)``.

        With ``search_radius > 0`` a coarse GICP (voxels twice as large) is first started from a
        grid of translations (``search_step`` apart, within ``search_radius``) and the fine
        registration starts from the coarse result with the best fitness.
        """
        if not math.isfinite(yaw0):
            raise ValueError(f"yaw0 must be finite, got {yaw0}")
        init = yaw_matrix(yaw0)
        if len(query_down) < self.num_neighbors or len(match_down) < self.num_neighbors:
            # Too few points to estimate covariances: nothing to verify, never accept.
            return init, 0.0
        if self.search_radius > 0:
            init = self._coarse_search(query_down, match_down, init)
        source, _ = self._prepare(query_down)
        target, target_tree = self._prepare(match_down)
        return self._gicp(source, query_down, target, target_tree, init, 1.0, self.max_iterations)

    def _prepare(self, points: np.ndarray) -> tuple[Any, Any]:
        import small_gicp

        cloud = small_gicp.PointCloud(np.ascontiguousarray(points, dtype=np.float64))
        tree = small_gicp.KdTree(cloud, num_threads=self.num_threads)
        small_gicp.estimate_covariances(cloud, tree, self.num_neighbors, self.num_threads)
        return cloud, tree

    def _gicp(
        self, source: Any, source_pts: np.ndarray, target: Any, target_tree: Any, init: np.ndarray, scale: float, iterations: int
    ) -> tuple[np.ndarray, float]:
        """One GICP run from ``init``; distances scaled by ``scale``. Returns (T, fitness)."""
        import small_gicp

        try:
            result = small_gicp.align(
                target,
                source,
                target_tree,
                init_T_target_source=init,
                registration_type="GICP",
                max_correspondence_distance=self.max_correspondence_distance * scale,
                num_threads=self.num_threads,
                max_iterations=iterations,
            )
        except RuntimeError as err:
            raise VerificationError(f"GICP failed: {err}") from err
        T = np.asarray(result.T_target_source, dtype=np.float64)
        if not np.all(np.isfinite(T)):
            return init, 0.0
        moved = np.asarray(source_pts, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        _, sq_dist = target_tree.batch_nearest_neighbor_search(moved, num_threads=self.num_threads)
        fitness = float(np.mean(np.asarray(sq_dist) <= (self.inlier_distance * scale) ** 2))
        return T, fitness

    def _coarse_search(self, query_down: np.ndarray, match_down: np.ndarray, init: np.ndarray) -> np.ndarray:
        """Best coarse alignment over a grid of initial translations (the yaw of ``init`` kept)."""
        import small_gicp

        def coarse(points: np.ndarray) -> np.ndarray:
            down = small_gicp.voxelgrid_sampling(np.ascontiguousarray(points, dtype=np.float64), 2.0 * self.voxel_size)
            return np.asarray(down.points())[:, :3]

        q, m = coarse(query_down), coarse(match_down)
        if len(q) < self.num_neighbors or len(m) < self.num_neighbors:
            return init
        source, _ = self._prepare(q)
        target, target_tree = self._prepare(m)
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
            T, fitness = self._gicp(source, q, target, target_tree, start, 2.0, min(self.max_iterations, 20))
            if fitness > best_fitness:
                best, best_fitness = T, fitness
        return best


def refine(
    xyz_query: np.ndarray, xyz_match: np.ndarray, yaw0: float = 0.0, verifier: Verifier | None = None
) -> tuple[np.ndarray, float]:
    """GICP from ``Rz(yaw0)`` and zero translation: ``(T_match_query 4x4, fitness in [0, 1])``.

    ``verifier`` supplies the settings (voxel size, inlier distance, ...); default ``Verifier()``.
    """
    v = verifier if verifier is not None else Verifier(max_clouds_in_memory=0)
    return v.register(v.downsample(xyz_query), v.downsample(xyz_match), yaw0)
