"""Split helpers shared by the evaluation protocols: which frames form the database, which are
queries, and which database frames are a query's positives.

All distances are planar, on the (x, y) of the poses (as LCPR and OverlapTransformer measure
them); every function takes plain arrays so that each protocol can be tested on synthetic
trajectories without any dataset on disk.

- :func:`greedy_spacing`: the LCPR database, built greedily in frame order: a frame joins when
  its nearest database frame so far is farther than ``spacing`` (1 m in LCPR).
- :func:`within_radius`: the LCPR query filter: keep a query when some database frame lies
  closer than ``radius`` (9 m in LCPR).
- :func:`causal_database`: the KITTI 00 / OverlapTransformer database of query ``q``: the frames
  more than ``gap`` frames older (frame ``j`` with ``j < q - gap``).
- :func:`query_positives`: every query's positives under an :class:`EvalSplit`, honouring its
  causal gap.
- :func:`causal_split` (one drive against its own past) and :func:`session_split` (a database
  session against a query session): the two protocol shapes, shared by the dataset modules.
"""

from __future__ import annotations

import numpy as np

from mptf_ros.datasets.base import EvalSplit, Sequence

__all__ = [
    "planar",
    "greedy_spacing",
    "nearest_distance",
    "within_radius",
    "frame_ids",
    "causal_database",
    "causal_queries",
    "query_positives",
    "causal_split",
    "session_split",
]


def planar(positions: np.ndarray) -> np.ndarray:
    """(N, 2) float64 x, y of (N, 2) or (N, 3) positions."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] not in (2, 3):
        raise ValueError(f"positions must be (N, 2) or (N, 3), got {positions.shape}")
    return positions[:, :2]


def greedy_spacing(positions: np.ndarray, spacing: float = 1.0, order: np.ndarray | None = None) -> np.ndarray:
    """Indices of a greedily spaced subset, in visiting order (LCPR's database).

    Frames are visited in ``order`` (default: index order); the first always joins, and each
    later one joins when its nearest already chosen frame is farther than ``spacing`` metres
    (strictly). A hash grid of ``spacing``-sized cells keeps this O(N).
    """
    xy = planar(positions)
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    visit = np.arange(len(xy)) if order is None else np.asarray(order, dtype=np.int64)
    grid: dict[tuple[int, int], list[int]] = {}
    chosen: list[int] = []
    sq = spacing * spacing
    for i in visit.tolist():
        p = xy[i]
        cx, cy = int(np.floor(p[0] / spacing)), int(np.floor(p[1] / spacing))
        near = False
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in grid.get((cx + dx, cy + dy), ()):
                    d = xy[j] - p
                    if d[0] * d[0] + d[1] * d[1] <= sq:
                        near = True
                        break
                if near:
                    break
            if near:
                break
        if not near:
            chosen.append(i)
            grid.setdefault((cx, cy), []).append(i)
    return np.asarray(chosen, dtype=np.int64)


def nearest_distance(query_positions: np.ndarray, db_positions: np.ndarray) -> np.ndarray:
    """Planar distance from each query to its nearest database position (inf when the
    database is empty)."""
    q, d = planar(query_positions), planar(db_positions)
    if len(d) == 0:
        return np.full(len(q), np.inf)
    if len(q) == 0:
        return np.zeros(0)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(d).query(q, k=1)
    return np.asarray(dist, dtype=np.float64)


def within_radius(query_positions: np.ndarray, db_positions: np.ndarray, radius: float = 9.0) -> np.ndarray:
    """(Q,) bool: the query has a database position closer than ``radius`` (strictly, as LCPR)."""
    if radius <= 0:
        raise ValueError(f"radius must be positive, got {radius}")
    return nearest_distance(query_positions, db_positions) < radius


def frame_ids(seq: Sequence) -> np.ndarray:
    """The original frame numbers of a sequence's scans (``meta["frame_ids"]``, e.g. when only
    some KITTI scans exist), else 0..F-1. The causal gap counts these numbers."""
    ids = seq.meta.get("frame_ids")
    if ids is None:
        return np.arange(len(seq), dtype=np.int64)
    ids = np.asarray(ids, dtype=np.int64)
    if ids.shape != (len(seq),):
        raise ValueError(f"{seq.name}: meta['frame_ids'] has shape {ids.shape}, expected ({len(seq)},)")
    return ids


def causal_database(ids: np.ndarray, q: int, gap: int) -> np.ndarray:
    """Sequence indices of the database of query index ``q``: frames whose id is below
    ``ids[q] - gap`` (OverlapTransformer: query ``i`` searches ``des_list[:i - 100]``)."""
    ids = np.asarray(ids, dtype=np.int64)
    if gap < 0:
        raise ValueError(f"gap must be >= 0, got {gap}")
    return np.flatnonzero(ids < ids[int(q)] - gap)


def causal_queries(ids: np.ndarray, gap: int) -> np.ndarray:
    """Sequence indices that have a non-empty causal database (id above ``min(ids) + gap``)."""
    ids = np.asarray(ids, dtype=np.int64)
    if len(ids) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(ids > ids.min() + gap)


def query_positives(split: EvalSplit) -> list[np.ndarray]:
    """For each entry of ``split.q_idx``, the database Sequence indices (a subset of
    ``split.db_idx``, ascending) within ``split.positive_radius`` (planar, strictly closer),
    restricted to the query's causal database when ``split.causal_gap_frames`` is set."""
    from scipy.spatial import cKDTree

    db_idx = np.asarray(split.db_idx, dtype=np.int64)
    q_idx = np.asarray(split.q_idx, dtype=np.int64)
    db_xy = planar(split.database.positions)[db_idx]
    q_xy = planar(split.queries.positions)[q_idx]
    out: list[np.ndarray] = []
    if len(db_idx) == 0:
        return [np.zeros(0, dtype=np.int64) for _ in q_idx]
    tree = cKDTree(db_xy)
    # query_ball_point is inclusive; shrink by one ulp-ish margin for the strict comparison.
    hits = tree.query_ball_point(q_xy, r=np.nextafter(split.positive_radius, 0.0))
    gap = split.causal_gap_frames
    if gap is not None:
        if split.database is not split.queries:
            raise ValueError(f"{split.name}: a causal gap needs the database and queries to be one sequence")
        ids = frame_ids(split.queries)
        db_ids = ids[db_idx]
    for k, h in enumerate(hits):
        sel = np.asarray(h, dtype=np.int64)
        if gap is not None:
            sel = sel[db_ids[sel] < ids[q_idx[k]] - gap]
        out.append(np.sort(db_idx[sel]))
    return out


def causal_split(seq: Sequence, gap_frames: int = 100, positive_radius: float = 9.0, name: str | None = None) -> EvalSplit:
    """One drive against its own past: every frame with a non-empty causal database is a
    query; the database of a query is the frames more than ``gap_frames`` older (in
    :func:`frame_ids`). Queries without a revisit stay in (true negatives of the PR curve)."""
    if gap_frames < 0:
        raise ValueError(f"gap_frames must be >= 0, got {gap_frames}")
    return EvalSplit(
        name=name or f"{seq.name}:causal{gap_frames}",
        database=seq,
        db_idx=np.arange(len(seq), dtype=np.int64),
        queries=seq,
        q_idx=causal_queries(frame_ids(seq), gap_frames),
        positive_radius=positive_radius,
        causal_gap_frames=int(gap_frames),
    )


def session_split(
    database: Sequence,
    queries: Sequence,
    positive_radius: float = 9.0,
    db_spacing: float | None = None,
    query_spacing: float | None = None,
    drop_unmatched: bool = True,
    name: str | None = None,
) -> EvalSplit:
    """A database session against a query session (same world frame): the database is every
    frame of the first (or a greedy ``db_spacing`` subset), the queries every frame of the
    second (or a greedy ``query_spacing`` subset), without those farther than
    ``positive_radius`` from every database frame when ``drop_unmatched``."""
    if database is queries:
        raise ValueError("a session split needs two different sequences")
    db_idx = np.arange(len(database)) if db_spacing is None else np.sort(greedy_spacing(database.positions, db_spacing))
    q_idx = np.arange(len(queries)) if query_spacing is None else np.sort(greedy_spacing(queries.positions, query_spacing))
    if drop_unmatched and len(q_idx):
        q_idx = q_idx[within_radius(queries.positions[q_idx], database.positions[db_idx], positive_radius)]
    return EvalSplit(
        name=name or f"{database.name}->{queries.name}",
        database=database,
        db_idx=np.asarray(db_idx, dtype=np.int64),
        queries=queries,
        q_idx=np.asarray(q_idx, dtype=np.int64),
        positive_radius=positive_radius,
    )
