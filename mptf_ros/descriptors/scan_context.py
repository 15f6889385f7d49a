"""Scan Context (Kim and Kim, IROS 2018): the classic training-free place descriptor.

A scan is cut into a polar grid of ``num_rings`` rings x ``num_sectors`` sectors out to
``max_range`` metres; each bin keeps the highest point (z + ``lidar_height``, so the ground is
about 0), empty bins 0. Two descriptors are compared at every column shift: the distance is
``1 - mean cosine similarity`` of the sector columns that are non-empty in both, minimised over
the shift; the best shift gives the yaw. The *ring key* (the mean of every ring, rotation
invariant) is the short vector used to find candidates in a FAISS index before that exact
comparison.

Conventions shared with the rest of the package: sector ``j`` is
``projection.azimuth_columns(xyz, num_sectors)``, so rotating a scan by +theta moves its sectors
by ``-theta * S / 2pi``; the yaw returned is the rotation that takes the query scan onto the
match scan (``match ~= Rz(yaw) @ query``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mptf_ros.descriptors.base import squared_l2, stack_pairs
from mptf_ros.descriptors.projection import azimuth_columns
from mptf_ros.poses import wrap_angle
from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "ScanContextDescriptor",
    "ScanContextConfig",
    "scan_context",
    "ring_key",
    "sector_key",
    "sc_distance",
    "sc_distances",
    "sc_distance_matrix",
    "shift_to_yaw",
    "quantize",
    "dequantize",
]


@dataclass(frozen=True)
class ScanContextConfig:
    """Grid of the descriptor (the paper's 20 x 60 over 80 m) and its byte quantisation."""

    num_rings: int = 20
    num_sectors: int = 60
    max_range: float = 80.0
    lidar_height: float = 2.0
    #: metres per step of the uint8 signature stored in the database (255 steps = 25.5 m)
    height_step: float = 0.1

    def __post_init__(self) -> None:
        if self.num_rings <= 0 or self.num_sectors <= 0:
            raise ValueError(f"num_rings and num_sectors must be positive, got {self.num_rings}, {self.num_sectors}")
        if self.max_range <= 0 or self.height_step <= 0:
            raise ValueError(f"max_range and height_step must be positive, got {self.max_range}, {self.height_step}")


def scan_context(xyz: np.ndarray, cfg: ScanContextConfig | None = None) -> np.ndarray:
    """The Scan Context of a scan, ``(num_rings, num_sectors) float32``: max height per bin.

    Points at horizontal range 0 or beyond ``max_range`` are ignored. Heights are
    ``z + lidar_height`` clipped below at 0 (as the reference implementation, so an empty bin
    and a bin holding only the ground both read 0).
    """
    cfg = cfg or ScanContextConfig()
    pts = np.asarray(xyz)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"xyz must be an (N, 3) array, got shape {pts.shape}")
    pts = pts[:, :3].astype(np.float32, copy=False)  # float32: twice as fast, sub-mm at 80 m
    rho = np.hypot(pts[:, 0], pts[:, 1])
    keep = np.isfinite(rho) & np.isfinite(pts[:, 2]) & (rho > 0.0) & (rho < cfg.max_range)
    pts, rho = pts[keep], rho[keep]
    ring = np.minimum((rho * np.float32(cfg.num_rings / cfg.max_range)).astype(np.int64), cfg.num_rings - 1)
    sector = azimuth_columns(pts, cfg.num_sectors)
    height = np.maximum(pts[:, 2] + np.float32(cfg.lidar_height), np.float32(0.0)).astype(np.float64)
    sc = np.zeros(cfg.num_rings * cfg.num_sectors, dtype=np.float64)
    np.maximum.at(sc, ring * cfg.num_sectors + sector, height)
    return sc.reshape(cfg.num_rings, cfg.num_sectors).astype(np.float32)


def ring_key(sc: np.ndarray) -> np.ndarray:
    """Mean of every ring, ``(num_rings,) float32``: invariant to the scan's yaw."""
    return np.asarray(sc, dtype=np.float32).mean(axis=1)


def sector_key(sc: np.ndarray) -> np.ndarray:
    """Mean of every sector column, ``(num_sectors,) float32``: shifts with the yaw."""
    return np.asarray(sc, dtype=np.float32).mean(axis=0)


def quantize(sc: np.ndarray, cfg: ScanContextConfig | None = None) -> np.ndarray:
    """The descriptor as bytes for the database: ``round(h / height_step)`` clipped to 255,
    flattened ring-major, ``(num_rings * num_sectors,) uint8``."""
    cfg = cfg or ScanContextConfig()
    q = np.clip(np.rint(np.asarray(sc, dtype=np.float64) / cfg.height_step), 0, 255)
    return q.astype(np.uint8).reshape(-1)


def dequantize(signature: np.ndarray, cfg: ScanContextConfig | None = None) -> np.ndarray:
    """Inverse of :func:`quantize`: ``(num_rings, num_sectors) float32`` heights in metres."""
    cfg = cfg or ScanContextConfig()
    sig = np.asarray(signature)
    if sig.size != cfg.num_rings * cfg.num_sectors:
        raise ValueError(
            f"a Scan Context signature has {cfg.num_rings * cfg.num_sectors} bytes "
            f"({cfg.num_rings} x {cfg.num_sectors}), got {sig.size}"
        )
    return (sig.astype(np.float32) * np.float32(cfg.height_step)).reshape(cfg.num_rings, cfg.num_sectors)


def sc_distances(sc_query: np.ndarray, sc_match: np.ndarray) -> np.ndarray:
    """Distance at every shift ``k``, ``(num_sectors,) float64``.

    ``d[k] = 1 - mean_j cos(sc_query[:, (j + k) % S], sc_match[:, j])`` over the columns ``j``
    non-empty in both; 1 when no column pair is. Shift ``k`` means the match is the query
    rotated by ``+k * 2pi / S``.
    """
    q = np.asarray(sc_query, dtype=np.float64)
    m = np.asarray(sc_match, dtype=np.float64)
    if q.ndim != 2 or q.shape != m.shape:
        raise ValueError(f"Scan Contexts must be 2-D of the same shape, got {q.shape} and {m.shape}")
    s = q.shape[1]
    qn, mn = np.linalg.norm(q, axis=0), np.linalg.norm(m, axis=0)
    qv, mv = qn > 0, mn > 0
    # cosine of every (query column a, match column b) pair; shift k sums the pairs (j + k, j)
    cos = (q / np.where(qv, qn, 1.0)).T @ (m / np.where(mv, mn, 1.0))
    idx = (np.arange(s)[None, :] + np.arange(s)[:, None]) % s  # idx[k, j] = (j + k) % S
    cols = np.arange(s)[None, :]
    total = cos[idx, cols].sum(axis=1)
    count = (qv[idx] & mv[None, :]).sum(axis=1)
    return 1.0 - np.where(count > 0, total / np.maximum(count, 1), 0.0)


def sc_distance_matrix(queries: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sc_distances` minimised over the shifts for every (query, database) pair, as one
    matrix product per shift: ``(distance (Q, D), best shift (Q, D))``. The one vectorised form
    (the node's rerank and the evaluation both use it); :func:`sc_distances` is its oracle."""
    q = np.asarray(queries, dtype=np.float64)
    db = np.asarray(database, dtype=np.float64)
    if q.ndim != 3 or db.ndim != 3 or q.shape[1:] != db.shape[1:]:
        raise ValueError(f"Scan Contexts must be (N, rings, sectors) alike, got {q.shape} and {db.shape}")
    _, r, s = q.shape
    qn_norm = np.linalg.norm(q, axis=1)  # (Q, S)
    dn_norm = np.linalg.norm(db, axis=1)
    qn = q / np.where(qn_norm > 0, qn_norm, 1.0)[:, None, :]
    dn = (db / np.where(dn_norm > 0, dn_norm, 1.0)[:, None, :]).reshape(len(db), r * s)
    qnz = (qn_norm > 0).astype(np.float64)
    dnz = (dn_norm > 0).astype(np.float64)
    best = np.full((len(q), len(db)), np.inf)
    shift = np.zeros((len(q), len(db)), dtype=np.int64)
    for k in range(s):
        qk = np.roll(qn, -k, axis=2).reshape(len(q), r * s)  # qk[:, :, j] = q[:, :, (j + k) % S]
        sim = qk @ dn.T
        count = np.roll(qnz, -k, axis=1) @ dnz.T
        dist = np.where(count > 0, 1.0 - sim / np.maximum(count, 1.0), 1.0)
        better = dist < best
        best[better] = dist[better]
        shift[better] = k
    return best, shift


def sc_distance(sc_query: np.ndarray, sc_match: np.ndarray) -> tuple[float, int]:
    """The Scan Context distance in [0, 2] (0 = identical up to yaw) and its best shift ``k``."""
    d = sc_distances(sc_query, sc_match)
    k = int(np.argmin(d))
    return float(d[k]), k


def shift_to_yaw(shift: int, num_sectors: int) -> float:
    """The yaw (rad, in [-pi, pi)) of a best shift: the match is the query rotated by it."""
    return wrap_angle(shift * 2.0 * math.pi / num_sectors)


class ScanContextDescriptor:
    """Scan Context (20 rings x 60 sectors, 80 m): ring key in FAISS, exact shift distance after."""

    name = "scan_context"
    model_sha256 = ""
    #: the reference implementation's threshold range is 0.1-0.3; 0.2 as SC-LeGO-LOAM
    default_distance_threshold = 0.2

    def __init__(
        self,
        sensor: SensorConfig | None = None,
        config: ScanContextConfig | None = None,
        num_candidates: int = 10,
    ) -> None:
        self.sensor = sensor or SensorConfig.nuscenes()
        self.config = config or ScanContextConfig(max_range=self.sensor.max_range)
        if num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        self.num_candidates = int(num_candidates)
        self.dim = self.config.num_rings

    def project(self, cloud: Cloud) -> np.ndarray:
        return scan_context(cloud.xyz, self.config)

    def embed(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The quantised grid is what the database keeps; the ring key comes from the same
        # quantised values so a stored and a fresh descriptor agree exactly.
        signature = quantize(inputs, self.config)
        grid = dequantize(signature, self.config)
        return ring_key(grid).astype(np.float32), signature

    def describe(self, cloud: Cloud) -> tuple[np.ndarray, np.ndarray]:
        return self.embed(self.project(cloud))

    def search_k(self, top_k: int) -> int:
        """Ring-key neighbours fetched from FAISS before the exact comparison."""
        return max(int(top_k), self.num_candidates)

    def describe_many(self, clouds: Iterable[Cloud]) -> tuple[np.ndarray, np.ndarray]:
        """``(ring keys (N, rings), quantised grids (N, rings * sectors))`` of many clouds."""
        return stack_pairs([self.describe(c) for c in clouds], self.dim)

    def distances(self, query: tuple[np.ndarray, np.ndarray], database: tuple[np.ndarray, np.ndarray],
                  allowed: np.ndarray | None = None, exhaustive: bool = False, fetch: int = 25) -> np.ndarray:
        """``(Q, D)`` Scan Context distances as the node ranks them: the ``search_k(fetch)``
        nearest ring keys among the ``allowed`` entries, then the exact best-shift distance on
        the stored grids; the others inf. ``exhaustive``: the exact distance against every
        allowed entry (the paper's protocol)."""
        q_grid = np.stack([dequantize(s, self.config) for s in query[1]])
        db_grid = np.stack([dequantize(s, self.config) for s in database[1]])
        ok = np.ones((len(q_grid), len(db_grid)), dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
        if exhaustive:
            d, _ = sc_distance_matrix(q_grid, db_grid)
            return np.where(ok, d, np.inf)
        keys = np.sqrt(np.maximum(squared_l2(query[0], database[0]), 0.0))
        keys[~ok] = np.inf
        n = min(self.search_k(fetch), len(db_grid))
        out = np.full(keys.shape, np.inf)
        for i in range(len(q_grid)):
            cand = np.argpartition(keys[i], n - 1)[:n] if n < len(db_grid) else np.arange(len(db_grid))
            cand = cand[np.isfinite(keys[i, cand])]
            if len(cand):
                out[i, cand] = sc_distance_matrix(q_grid[i:i + 1], db_grid[cand])[0][0]
        return out

    def rerank(self, vector: np.ndarray, signature: np.ndarray, matches: Sequence[Any]) -> list[tuple[Any, float, float]]:
        query = dequantize(signature, self.config)
        usable = [m for m in matches if m.signature is not None]
        if not usable:
            return []
        grids = np.stack([dequantize(m.signature, self.config) for m in usable])
        d, best = sc_distance_matrix(query[None], grids)  # one vectorised pass
        out = [(m, float(d[0, i]), shift_to_yaw(int(best[0, i]), self.config.num_sectors)) for i, m in enumerate(usable)]
        out.sort(key=lambda t: t[1])
        return out
