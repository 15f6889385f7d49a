"""Geometric verification of loop candidates: relative yaw from azimuth signatures, then GICP.

A descriptor match only says "these places look alike". Before a candidate reaches the pose
graph it is checked here:

1. ``yaw_from_signatures`` finds the circular shift between two azimuth signatures
   (``projection.azimuth_signature``: one byte per column, small enough to live in the
   descriptor database) with an FFT cross-correlation and refines the peak to a fraction of a
   column (parabola through the peak and its two neighbours).
2. :class:`Verifier` registers the voxel-downsampled query cloud onto the match cloud with
   small_gicp (GICP), starting from that yaw and zero translation, and accepts the pair only
   when (a) the *fitness*, the share of query points with a match point within
   ``inlier_distance`` after registration, reaches ``min_fitness`` and (b) the registration
   is *constrained*: the weakest direction of the translation part of the GICP Hessian, per
   inlier, reaches ``min_constraint``. Two look-alike straight streets fit each other well
   while sliding along the street: fitness alone cannot tell, the Hessian can.

Every keyframe cloud is prepared once (downsampled, covariances, KD-trees at two resolutions:
most of the cost of a check) when it is added, and the prepared clouds are cached by memory
size. A check runs coarse to fine: GICP on clouds of three times the voxel size first (it converges
from further away, at a third of the cost), where a wrong candidate is rejected early when
its fitness stays low, then a few fine iterations.

Conventions: the yaw is the rotation that takes the query scan onto the match
scan (``match ~= Rz(yaw) @ query`` for a pure rotation); ``T_match_query`` maps query points
into the match frame. Rotating a cloud by +theta moves its columns by ``-theta * W / 2pi``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mptf_ros.config import VerificationConfig as _DEFAULTS
from mptf_ros.descriptors.signature import azimuth_signature, yaw_from_signatures
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.verification.cloud_store import CloudStoreError, KeyframeCloudStore
from mptf_ros.verification.registration import (
    PreparedCloud,
    Registrar,
    VerificationError,
    VerificationResult,
)

if TYPE_CHECKING:
    from mptf_ros.config import VerificationConfig as VerificationConfigT

__all__ = ["Verifier", "relative_yaw", "refine", "YAW_SEARCH_CANDIDATES"]

#: ``yaw_search`` runs for the first this many matches of a keyframe only: a true match that
#: needs it is nearly always among them, and on a drive outside the map every wrong one paid
#: about 40 ms more (validation drives 5161/5162: same recall, a fifth less verification).
YAW_SEARCH_CANDIDATES = 3


def _check_xyz(xyz: np.ndarray, name: str = "xyz") -> np.ndarray:
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name} must be an (N, 3) array of points, got shape {arr.shape}")
    return arr[:, :3]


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


class Verifier(Registrar):
    """GICP verification of loop candidates against stored keyframe clouds.

    ``add_cloud(id, xyz)`` downsamples, stores and prepares a keyframe and returns the
    prepared cloud, which is what a query is checked with; ``check(query, match_id, yaw0)``
    registers a prepared query onto a stored keyframe. The downsampled clouds live in a
    :class:`~mptf_ros.verification.cloud_store.KeyframeCloudStore` (``max_clouds_in_memory`` in memory,
    up to ``max_clouds_on_disk`` spilled under ``cache_root``); the prepared ones in an LRU of
    at most ``prepared_cache_mb``.

    A check is coarse to fine: GICP on clouds of three times the voxel size (correspondences and
    inliers twice as far) for at most ``coarse_iterations``, which converges from a few metres
    further than the fine clouds alone and at a third of the cost; a pair whose coarse
    fitness is under ``coarse_min_fitness`` is rejected there (``early_reject``); otherwise
    the fine GICP refines it for at most ``fine_iterations`` and the fitness and constraint
    rules decide. GICP starts from the candidate's yaw and zero translation; ``search_radius``
    (m) adds a search over initial translations for candidates up to about that far apart, at
    the cost of one coarse GICP per grid point.
    """

    def __init__(
        self,
        max_clouds_in_memory: int = _DEFAULTS.max_clouds_in_memory,
        max_clouds_on_disk: int = _DEFAULTS.max_clouds_on_disk,
        cache_root: str | Path | None = None,
        prepared_cache_mb: float = _DEFAULTS.prepared_cache_mb,
        min_range: float = 1.0,
        max_range: float = 80.0,
        journal: str | Path | None = None,
        **registration: Any,
    ) -> None:
        """The cloud store's limits (``journal``: see
        :class:`~mptf_ros.verification.cloud_store.KeyframeCloudStore`) and the sensor's
        range; ``registration``: the settings of
        :class:`~mptf_ros.verification.registration.Registrar` (``inlier_distance``, ``min_fitness``, ...)."""
        super().__init__(**registration)
        if not (math.isfinite(prepared_cache_mb) and prepared_cache_mb >= 0):
            raise ValueError(f"need prepared_cache_mb >= 0, got {prepared_cache_mb}")
        if not 0.0 <= min_range < max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {min_range}, {max_range}")
        self.min_range = float(min_range)
        self.max_range = float(max_range)
        self.store = KeyframeCloudStore(max_clouds_in_memory, max_clouds_on_disk, cache_root, journal)
        self.prepared_cache_bytes = int(prepared_cache_mb * 1e6)
        self._prepared: OrderedDict[int, PreparedCloud] = OrderedDict()
        self._prepared_bytes = 0
        #: clouds prepared again because they had left the prepared cache
        self.prepared_misses = 0
        self._ahead: Any = iter(())  # prepare_ahead's walk over the loaded map's keyframes

    @classmethod
    def from_config(cls, cfg: VerificationConfigT, sensor: SensorConfig) -> Verifier:
        """From the ``verification`` section of the config and the sensor's range limits."""
        return cls(**cls.config_kwargs(cfg, sensor))

    @staticmethod
    def config_kwargs(cfg: VerificationConfigT, sensor: SensorConfig) -> dict[str, Any]:
        """The constructor's arguments for a config section and a sensor."""
        return dict(
            inlier_distance=cfg.inlier_distance, min_fitness=cfg.min_fitness, voxel_size=cfg.voxel_size,
            min_constraint=cfg.min_constraint, coarse_iterations=cfg.coarse_iterations,
            coarse_min_fitness=cfg.coarse_min_fitness, fine_iterations=cfg.fine_iterations,
            max_clouds_in_memory=cfg.max_clouds_in_memory, max_clouds_on_disk=cfg.max_clouds_on_disk,
            cache_root=cfg.cache_dir or None, prepared_cache_mb=cfg.prepared_cache_mb,
            min_range=sensor.min_range, max_range=sensor.max_range, start_hypotheses=cfg.start_hypotheses,
            yaw_search=cfg.yaw_search,
            max_translation=cfg.max_translation,
        )

    # -- keyframes ------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.store)

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self.store

    @property
    def in_memory(self) -> int:
        """Number of downsampled keyframe clouds held in memory (the rest are on disk)."""
        return self.store.in_memory

    def downsample(self, xyz: np.ndarray, voxel_size: float | None = None) -> np.ndarray:
        """Points within ``[min_range, max_range)``, voxel-downsampled: ``(M, 3) float32``."""
        import small_gicp

        pts = _check_xyz(xyz).astype(np.float64)
        r = np.linalg.norm(pts, axis=1)
        pts = pts[np.isfinite(r) & (r >= self.min_range) & (r < self.max_range)]
        if len(pts) == 0:
            return np.zeros((0, 3), dtype=np.float32)
        down = small_gicp.voxelgrid_sampling(np.ascontiguousarray(pts), voxel_size or self.voxel_size)
        return np.asarray(down.points())[:, :3].astype(np.float32)

    def add_cloud(self, keyframe_id: int, xyz: np.ndarray) -> PreparedCloud:
        """Downsample, store and prepare the cloud of ``keyframe_id``; returns it prepared."""
        key = int(keyframe_id)
        down = self.downsample(xyz)
        self.store.add(key, down)
        prepared = self.prepare(down)
        self._cache(key, prepared)
        return prepared

    def store_cloud(self, keyframe_id: int, xyz: np.ndarray) -> None:
        """Downsample and store the cloud of ``keyframe_id`` without preparing it (cheap: for
        keyframes whose own check is skipped; prepared when a later query matches them)."""
        self.store.add(int(keyframe_id), self.downsample(xyz))

    def cloud(self, keyframe_id: int) -> np.ndarray:
        """The stored downsampled cloud of ``keyframe_id`` (read back from disk if spilled)."""
        try:
            return self.store.get(int(keyframe_id))
        except KeyError:
            raise VerificationError(f"no cloud stored for keyframe {int(keyframe_id)}") from None
        except CloudStoreError as err:
            raise VerificationError(str(err)) from err

    def prepared(self, keyframe_id: int) -> PreparedCloud:
        """The prepared cloud of a stored keyframe (from the cache, else prepared again)."""
        key = int(keyframe_id)
        hit = self._prepared.get(key)
        if hit is not None:
            self._prepared.move_to_end(key)
            return hit
        prepared = self.prepare(self.cloud(key))
        self.prepared_misses += 1
        self._cache(key, prepared)
        return prepared

    def prepare_ahead(self) -> bool:
        """Prepare one keyframe of the map loaded by :meth:`open_archive` that is not prepared yet,
        while the prepared cache has room (never evicting): what a worker does while it waits,
        so a localisation's first checks against each map keyframe do not pay for it (a
        sixth of the verification time along a 300-keyframe map). False when there is nothing
        left to prepare or no room."""
        for key in self._ahead:
            if key in self._prepared:
                continue
            try:
                prepared = self.prepare(self.cloud(key))
            except VerificationError:
                continue  # an unreadable cloud: its own check will say so
            if self._prepared_bytes + prepared.nbytes > self.prepared_cache_bytes:
                self._ahead = iter(())
                return False
            self._cache(key, prepared)
            return True
        return False

    def _cache(self, key: int, prepared: PreparedCloud) -> None:
        old = self._prepared.pop(key, None)
        if old is not None:
            self._prepared_bytes -= old.nbytes
        if prepared.nbytes > self.prepared_cache_bytes:
            return
        self._prepared[key] = prepared
        self._prepared_bytes += prepared.nbytes
        while self._prepared_bytes > self.prepared_cache_bytes:
            _, dropped = self._prepared.popitem(last=False)
            self._prepared_bytes -= dropped.nbytes

    def close(self) -> None:
        """Drop every stored cloud and remove the spill folder."""
        self._prepared.clear()
        self._prepared_bytes = 0
        self.store.close()

    def stats(self) -> dict[str, int]:
        """Clouds stored, in memory, evicted from the store, prepared again after leaving the
        prepared cache."""
        return {"clouds_stored": len(self.store), "clouds_in_memory": self.store.in_memory,
                "clouds_evicted": self.store.evicted, "prepared_misses": self.prepared_misses}

    def open_archive(self, map_path: str | Path, map_id: str, binding: dict[str, Any] | None) -> int:
        """Read the clouds the store does not hold from a saved map's ``<map>.clouds/`` (the
        one ``binding`` of map ``map_id`` names); returns how many it holds. ``MapError`` with
        the reason when they cannot be used."""
        from mptf_ros.verification.cloud_store import MapClouds

        self.store.archive = MapClouds.open(map_path, map_id, binding)
        self._ahead = iter(sorted(self.store.archive.entries))
        return len(self.store.archive)

    def save_map(self, map_path: str | Path, map_id: str, keys: list[int]) -> dict[str, Any]:
        """Write the clouds of the keyframes ``keys`` beside a map about to be saved
        (``<map>.clouds/<map_id>/``); returns the binding its file records."""
        return self.store.save_map(map_path, map_id, keys, self.voxel_size)

    # -- checks ---------------------------------------------------------------------------

    def check_keyframe(
        self, keyframe_id: int | None, xyz: np.ndarray, matches: list[tuple[int, float]], first_accepted: bool = False,
        priors: dict[int, np.ndarray] | None = None,
    ) -> list[VerificationResult | VerificationError | None]:
        """A keyframe's whole verification: store and prepare its cloud (``keyframe_id`` None:
        a query that is not stored, prepared only when it has matches), then check it against
        each ``(match_id, yaw0)``. Per match: the result, ``None`` when no cloud of the match
        is stored, or the ``VerificationError`` when its cloud cannot be read.
        ``first_accepted``: stop after the first accepted match (localisation needs one pose,
        and the checks of the others cost the most); the list ends there. ``priors``: match id
        -> predicted ``T_match_query``, tried first (see :meth:`Registrar._align`)."""
        priors = priors or {}
        if keyframe_id is not None:
            query = self.add_cloud(keyframe_id, xyz)
        elif matches:
            query = self.prepare(self.downsample(xyz))
        out: list[VerificationResult | VerificationError | None] = []
        for rank, (match_id, yaw0) in enumerate(matches):
            if match_id not in self:
                out.append(None)
                continue
            try:
                out.append(self.check(query, match_id, yaw0 if math.isfinite(yaw0) else 0.0,
                                      yaw_search=self.yaw_search and rank < YAW_SEARCH_CANDIDATES,
                                      prior=priors.get(match_id)))
            except VerificationError as err:
                out.append(err)
            if first_accepted and isinstance(out[-1], VerificationResult) and out[-1].accepted:
                break
        return out

    def check(self, query: PreparedCloud, match_id: int, yaw0: float = 0.0,
              yaw_search: bool | None = None, prior: np.ndarray | None = None) -> VerificationResult:
        """Register a prepared query onto stored keyframe ``match_id`` from ``Rz(yaw0)``
        (``yaw_search``: None, as configured; ``prior``: a predicted pose tried first)."""
        return self._align(query, self.prepared(match_id), yaw0, yaw_search=yaw_search, prior=prior)


def refine(
    xyz_query: np.ndarray, xyz_match: np.ndarray, yaw0: float = 0.0, verifier: Verifier | None = None
) -> tuple[np.ndarray, float]:
    """GICP from ``Rz(yaw0)`` and zero translation: ``(T_match_query 4x4, fitness in [0, 1])``.

    ``verifier`` supplies the settings (voxel size, inlier distance, ...); default ``Verifier()``.
    """
    v = verifier if verifier is not None else Verifier(max_clouds_in_memory=0, max_clouds_on_disk=0)
    return v.register(v.downsample(xyz_query), v.downsample(xyz_match), yaw0)
