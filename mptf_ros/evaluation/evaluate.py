"""Evaluate a descriptor (an MPTF model file or Scan Context) under a protocol.

One code path for every descriptor and protocol: describe the database and query frames of
each :class:`EvalSplit`, rank the allowed database frames by descriptor distance, and compute
Recall@N, max F1 and the PR AUC overall and per query category. ``write_results`` writes the
results folder (``metrics.json``, the config used, per-query arrays and plots).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.datasets.base import EvalSplit, Sequence
from mptf_ros.descriptors.base import Descriptor
from mptf_ros.descriptors.projection import rotate_z
from mptf_ros.evaluation import metrics as M
from mptf_ros.evaluation.ground_truth import CATEGORIES, allowed_database, ground_truth, query_categories, rank_database
from mptf_ros.sensors.pointcloud import Cloud

__all__ = [
    "SplitRanker",
    "DescriptorStore",
    "QueryResults",
    "evaluate_split",
    "evaluate_splits",
    "report",
    "write_results",
    "cache_recall_at_1",
]

TOP_K = 25


def _frames(seq: Sequence, idx: np.ndarray, progress: bool, desc: str):
    it = np.asarray(idx, dtype=np.int64)
    if progress:
        from tqdm import tqdm

        return tqdm(it, desc=desc, unit="scan", leave=False)
    return it


def _cloud(seq: Sequence, i: int, yaw_deg: float) -> Cloud:
    c = seq[int(i)]
    xyz = c.xyz if yaw_deg == 0 else rotate_z(c.xyz, math.radians(yaw_deg))
    return Cloud(xyz, c.intensity, c.stamp_ns, c.frame_id)


class SplitRanker:
    """A split described and ranked by a :mod:`mptf_ros.descriptors` descriptor: the node's own
    ``describe`` and the ranking of its database query (``Descriptor.distances``), so the
    figures are those of what runs. ``exhaustive``: Scan Context's paper protocol instead (the
    exact distance against every database frame). ``key`` names it for the descriptor cache."""

    def __init__(self, descriptor: Descriptor, exhaustive: bool = False, batch: int = 16) -> None:
        self.descriptor = descriptor
        self.exhaustive = bool(exhaustive)
        self.batch = int(batch)
        self.name = descriptor.name
        identity = descriptor.model_sha256 or repr(getattr(descriptor, "config", ""))
        self.key = f"{descriptor.name}-{hashlib.sha1(identity.encode()).hexdigest()[:16]}"

    def describe(self, seq: Sequence, idx: np.ndarray, yaw_deg: float = 0.0, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(descriptors, signatures)`` of the frames ``idx`` (rotated by ``yaw_deg`` first). An
        ``mptf`` descriptor sees each sequence's clouds as coming from its own sensor (projected
        into the model's grid with that sensor's intensity units; one the model does not serve
        is refused with a ``ValueError``), so a database and queries of different LiDARs work."""
        use = getattr(self.descriptor, "use_input_sensor", None)
        if use is not None:
            use(seq.sensor)
        clouds = (_cloud(seq, i, yaw_deg) for i in _frames(seq, idx, progress, f"describe {seq.name}"))
        if self.descriptor.name == "mptf":
            return self.descriptor.describe_many(clouds, batch=self.batch)  # type: ignore[call-arg]
        return self.descriptor.describe_many(clouds)

    def distances(self, q: tuple[np.ndarray, np.ndarray], db: tuple[np.ndarray, np.ndarray],
                  allowed: np.ndarray | None = None, fetch: int = 25) -> np.ndarray:
        return self.descriptor.distances(q, db, allowed, exhaustive=self.exhaustive, fetch=fetch)


class DescriptorStore:
    """Descriptors cached on disk per (descriptor, sequence, frames, yaw), so the database of a
    split is described once across ``--yaw`` runs. ``folder=None`` caches in memory only."""

    def __init__(self, folder: Path | None = None) -> None:
        self.folder = Path(folder) if folder else None
        self._mem: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def get(self, ranker: SplitRanker, seq: Sequence, idx: np.ndarray, yaw_deg: float,
            progress: bool) -> tuple[np.ndarray, np.ndarray]:
        idx = np.asarray(idx, dtype=np.int64)
        src = str(seq.meta.get("folder", seq.meta.get("root", seq.name)))
        h = hashlib.sha1(f"{ranker.key}|{src}|{seq.name}|{yaw_deg:.6f}|".encode() + idx.tobytes()).hexdigest()[:20]
        if h in self._mem:
            return self._mem[h]
        path = self.folder / f"{h}.npz" if self.folder else None
        if path is not None and path.exists():
            with np.load(path) as f:
                pair = (f["descriptors"], f["signatures"])
        else:
            pair = ranker.describe(seq, idx, yaw_deg, progress)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp.npz")
                np.savez(tmp, descriptors=pair[0], signatures=pair[1])
                tmp.replace(path)
        self._mem[h] = pair
        return pair


@dataclass
class QueryResults:
    """Per-query outcome of one split: ``top_idx`` (Q, K) database sequence indices (-1 where
    none), ``top_dist`` (Q, K), ``hits`` (Q, K) positives among them, ``has_positive`` (Q,),
    ``categories`` (Q,) or None, query and top-1 positions for the trajectory plot."""

    split: str
    q_idx: np.ndarray
    top_idx: np.ndarray
    top_dist: np.ndarray
    hits: np.ndarray
    has_positive: np.ndarray
    categories: list[str | None] | None
    q_xy: np.ndarray
    db_xy: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)


def evaluate_split(
    split: EvalSplit,
    ranker: SplitRanker,
    yaw_deg: float = 0.0,
    k: int = TOP_K,
    store: DescriptorStore | None = None,
    categories: bool = False,
    progress: bool = False,
) -> QueryResults:
    """Describe, retrieve and score one split (query scans rotated by ``yaw_deg`` first)."""
    store = store or DescriptorStore()
    db_idx = np.asarray(split.db_idx, dtype=np.int64)
    q_idx = np.asarray(split.q_idx, dtype=np.int64)
    if len(db_idx) == 0 or len(q_idx) == 0:
        raise ValueError(f"{split.name}: empty database ({len(db_idx)}) or query set ({len(q_idx)})")
    gt = ground_truth(split)
    db_desc = store.get(ranker, split.database, db_idx, 0.0, progress)
    q_desc = store.get(ranker, split.queries, q_idx, float(yaw_deg), progress)
    allowed = allowed_database(split)
    cols = np.full((len(q_idx), k), -1, dtype=np.int64)
    dists = np.full((len(q_idx), k), np.inf)
    for start in range(0, len(q_idx), 1024):
        sl = slice(start, start + 1024)
        ok = None if allowed is None else allowed[sl]
        d = ranker.distances((q_desc[0][sl], q_desc[1][sl]), db_desc, ok, fetch=k)
        cols[sl], dists[sl] = rank_database(d, k, ok)
    top_idx = np.where(cols >= 0, db_idx[np.maximum(cols, 0)], -1)
    hits = np.zeros(top_idx.shape, dtype=bool)
    for qk, pos in enumerate(gt.positives):
        if len(pos):
            hits[qk] = np.isin(top_idx[qk], pos) & (top_idx[qk] >= 0)
    cats = query_categories(split, gt) if categories else None
    return QueryResults(
        split=split.name,
        q_idx=q_idx,
        top_idx=top_idx,
        top_dist=dists,
        hits=hits,
        has_positive=gt.has_positive,
        categories=cats,
        q_xy=split.queries.positions[q_idx, :2],
        db_xy=split.database.positions[db_idx, :2],
    )


def evaluate_splits(splits: list[EvalSplit], ranker: SplitRanker, **kw: Any) -> list[QueryResults]:
    return [evaluate_split(s, ranker, **kw) for s in splits]


def _block(hits: np.ndarray, has_pos: np.ndarray, top1: np.ndarray) -> dict[str, float]:
    if len(hits) == 0:
        return {"queries": 0}
    top1 = np.where(np.isfinite(top1), top1, 1e12)  # no allowed database frame: never accepted early
    return M.summary(hits, has_pos, top1)


def report(results: list[QueryResults], drop_without_positive: bool = False) -> dict[str, Any]:
    """The metrics JSON: overall, per split and per query category (where known).

    ``drop_without_positive`` leaves queries with no positive out entirely (the synthetic and
    LCPR protocols); otherwise they stay in the PR curve as true negatives / false positives
    (KITTI 00).
    """
    hits = np.concatenate([r.hits for r in results])
    has_pos = np.concatenate([r.has_positive for r in results])
    top1 = np.concatenate([r.top_dist[:, 0] for r in results])
    cats: list[str | None] = []
    known = all(r.categories is not None for r in results)
    if known:
        for r in results:
            cats.extend(r.categories or [])
    keep = has_pos if drop_without_positive else np.ones(len(has_pos), dtype=bool)
    out: dict[str, Any] = _block(hits[keep], has_pos[keep], top1[keep])
    out["queries_total"] = int(len(has_pos))
    out["splits"] = {}
    for r in results:
        kr = r.has_positive if drop_without_positive else np.ones(len(r.has_positive), dtype=bool)
        out["splits"][r.split] = _block(r.hits[kr], r.has_positive[kr], r.top_dist[kr, 0])
    if known:
        cat_arr = np.array([c if c is not None else "" for c in cats])
        for c in CATEGORIES:
            m = keep & (cat_arr == c)
            out[c] = _block(hits[m], has_pos[m], top1[m])
    return out


def write_results(
    out_dir: Path,
    metrics: dict[str, Any],
    results: list[QueryResults],
    config: dict[str, Any],
    plots: bool = True,
    yaw_study: dict[str, float] | None = None,
) -> Path:
    """Write ``metrics.json``, ``config.json`` (what was run), ``queries.npz`` (per-query
    results) and the plots into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
    (out_dir / "config.json").write_text(json.dumps(config, indent=2, default=str))
    np.savez_compressed(
        out_dir / "queries.npz",
        hits=np.concatenate([r.hits for r in results]),
        has_positive=np.concatenate([r.has_positive for r in results]),
        top_dist=np.concatenate([r.top_dist for r in results]),
        top_idx=np.concatenate([r.top_idx for r in results]),
        q_xy=np.concatenate([r.q_xy for r in results]),
        split=np.concatenate([[r.split] * len(r.q_idx) for r in results]),
        category=np.concatenate([[c or "" for c in (r.categories or [None] * len(r.q_idx))] for r in results]),
    )
    if plots:
        from mptf_ros.evaluation import plots as P

        P.plot_all(out_dir, results, yaw_study=yaw_study, title=str(config.get("descriptor", "")))
    return out_dir


def cache_recall_at_1(
    model: Any, db: Any, queries: Any, radius: float = 9.0, db_step: int = 1, q_step: int = 1,
    batch: int = 16, device: str = "cpu",
) -> float:
    """Recall@1 of an in-training network on two :class:`InputCache` objects of one world (the
    validation score of ``mptf train``): queries with no database frame within ``radius`` are
    left out."""
    import torch

    db_ids = np.arange(0, len(db), db_step)
    q_ids = np.arange(0, len(queries), q_step)
    dpos = db.positions[db_ids, :2]
    qpos = queries.positions[q_ids, :2]
    dd = np.linalg.norm(qpos[:, None] - dpos[None], axis=-1)
    has = dd.min(axis=1) < radius
    if not has.any():
        return float("nan")
    q_ids = q_ids[has]
    dd = dd[has]

    def desc(cache: Any, ids: np.ndarray) -> np.ndarray:
        out = []
        for s in range(0, len(ids), batch):
            r, b = cache.inputs(ids[s:s + batch])
            with torch.no_grad():
                out.append(model(torch.from_numpy(r).to(device), torch.from_numpy(b).to(device)).float().cpu().numpy())
        return np.concatenate(out)

    dq, ddb = desc(queries, q_ids), desc(db, db_ids)
    top1 = np.argmax(dq @ ddb.T, axis=1)  # unit vectors: max dot = min L2
    return float(np.mean(dd[np.arange(len(q_ids)), top1] < radius))

