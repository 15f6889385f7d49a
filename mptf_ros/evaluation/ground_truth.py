"""Ground truth and retrieval for an :class:`~mptf_ros.datasets.base.EvalSplit`.

Every protocol is an ``EvalSplit``: nuScenes/LCPR and NCLT (a database against query frames,
top-1 correct within 9 m), KITTI 00 (one drive against its own past: the database of query i
is the frames more than ``causal_gap_frames`` older), synthetic (session 0 against the other
sessions). This module turns a split into positives per query, retrieves the top K database
frames from descriptor distances (honouring the causal gap) and labels queries with the
query categories (same direction, opposite direction, lateral offset) where the poses allow it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mptf_ros.datasets.base import EvalSplit
from mptf_ros.datasets.splits import frame_ids, query_positives

__all__ = ["GroundTruth", "ground_truth", "allowed_database", "rank_database", "query_categories", "CATEGORIES"]

CATEGORIES = ("same_direction", "opposite_direction", "lateral_offset")


@dataclass
class GroundTruth:
    """Positives of every query of a split: ``positives[k]`` are database *sequence* indices
    (a subset of ``split.db_idx``) of query ``split.q_idx[k]``; ``nearest[k]`` the closest
    allowed database frame (sequence index, -1 when none) and its planar distance."""

    positives: list[np.ndarray]
    nearest: np.ndarray
    nearest_dist: np.ndarray

    @property
    def has_positive(self) -> np.ndarray:
        return np.array([len(p) > 0 for p in self.positives], dtype=bool)


def allowed_database(split: EvalSplit) -> np.ndarray | None:
    """(Q, D) bool mask of the database columns (``split.db_idx`` order) each query may
    retrieve, or None when every query sees the whole database (no causal gap)."""
    gap = split.causal_gap_frames
    if gap is None:
        return None
    if split.database is not split.queries:
        raise ValueError(f"{split.name}: a causal gap needs the database and queries to be one sequence")
    ids = frame_ids(split.queries)
    db_ids = ids[np.asarray(split.db_idx, dtype=np.int64)]
    q_ids = ids[np.asarray(split.q_idx, dtype=np.int64)]
    return db_ids[None, :] < (q_ids[:, None] - int(gap))


def ground_truth(split: EvalSplit) -> GroundTruth:
    """Positives (within ``split.positive_radius``, planar) and the nearest allowed database
    frame of every query."""
    positives = query_positives(split)
    db_idx = np.asarray(split.db_idx, dtype=np.int64)
    q_idx = np.asarray(split.q_idx, dtype=np.int64)
    db_xy = split.database.positions[db_idx, :2]
    q_xy = split.queries.positions[q_idx, :2]
    nearest = np.full(len(q_idx), -1, dtype=np.int64)
    nearest_dist = np.full(len(q_idx), np.inf)
    if len(db_idx) and len(q_idx):
        allowed = allowed_database(split)
        for start in range(0, len(q_idx), 512):
            sl = slice(start, start + 512)
            d = np.linalg.norm(q_xy[sl, None, :] - db_xy[None, :, :], axis=-1)
            if allowed is not None:
                d = np.where(allowed[sl], d, np.inf)
            j = np.argmin(d, axis=1)
            nd = d[np.arange(len(j)), j]
            ok = np.isfinite(nd)
            nearest[sl] = np.where(ok, db_idx[j], -1)
            nearest_dist[sl] = nd
    return GroundTruth(positives=positives, nearest=nearest, nearest_dist=nearest_dist)


def rank_database(dist: np.ndarray, k: int, allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Top ``k`` database columns of each query by ascending descriptor distance.

    ``dist`` (Q, D); ``allowed`` optional (Q, D) mask (forbidden columns are never returned).
    Returns ``(columns (Q, k), distances (Q, k))``; where fewer than ``k`` columns are allowed,
    the rest are -1 with distance inf.
    """
    dist = np.asarray(dist, dtype=np.float64)
    if dist.ndim != 2:
        raise ValueError(f"dist must be (Q, D), got {dist.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if allowed is not None:
        if allowed.shape != dist.shape:
            raise ValueError(f"allowed mask {allowed.shape} does not match distances {dist.shape}")
        dist = np.where(allowed, dist, np.inf)
    q, d = dist.shape
    kk = min(k, d)
    cols = np.full((q, k), -1, dtype=np.int64)
    vals = np.full((q, k), np.inf)
    if kk == 0:
        return cols, vals
    # A stable sort: ties are broken by column, so results do not depend on the platform.
    part = np.argsort(dist, axis=1, kind="stable")[:, :kk]
    pd = np.take_along_axis(dist, part, axis=1)
    finite = np.isfinite(pd)
    cols[:, :kk] = np.where(finite, part, -1)
    vals[:, :kk] = pd
    return cols, vals


def query_categories(split: EvalSplit, gt: GroundTruth) -> list[str | None]:
    """The category (same direction, opposite direction, lateral offset) of each query against its nearest database frame (synthetic towns):
    ``same_direction``, ``opposite_direction`` or ``lateral_offset``; None without a match."""
    from mptf_ros.world import query_category

    out: list[str | None] = []
    q_idx = np.asarray(split.q_idx, dtype=np.int64)
    for k, q in enumerate(q_idx):
        m = int(gt.nearest[k])
        if m < 0 or not len(gt.positives[k]):
            out.append(None)
            continue
        out.append(query_category(split.queries.poses[q], split.database.poses[m]))
    return out
