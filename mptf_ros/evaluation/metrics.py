"""Place-recognition metrics (paper): Recall@N, the top-1 precision-recall curve,
max F1 and the area under the PR curve.

Inputs are plain arrays so every protocol (nuScenes/LCPR, KITTI 00, NCLT, synthetic) and every
descriptor (MPTF-Net, Scan Context) goes through the same code:

- ``hits`` (Q, K) bool: whether the k-th retrieved database frame of each query is a positive;
- ``has_positive`` (Q,) bool: whether the query has any positive in its database at all;
- ``top1_dist`` (Q,) float: the descriptor distance of each query's top-1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["recall_at_n", "recall_curve", "PRCurve", "pr_curve", "max_f1", "pr_auc", "summary"]

DEFAULT_NS = (1, 5, 10, 20)


def _check(hits: np.ndarray, has_positive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hits = np.asarray(hits, dtype=bool)
    has_positive = np.asarray(has_positive, dtype=bool)
    if hits.ndim != 2:
        raise ValueError(f"hits must be (Q, K), got shape {hits.shape}")
    if has_positive.shape != (hits.shape[0],):
        raise ValueError(f"has_positive must be ({hits.shape[0]},), got {has_positive.shape}")
    if np.any(hits & ~has_positive[:, None]):
        raise ValueError("a query without any positive cannot have a positive among its retrievals")
    return hits, has_positive


def recall_at_n(hits: np.ndarray, has_positive: np.ndarray, n: int) -> float:
    """Share of queries with at least one positive whose top ``n`` hold a positive.

    ``n`` larger than the number of retrieved columns uses all of them. Queries without any
    positive are left out; with no such query at all the recall is NaN.
    """
    hits, has_positive = _check(hits, has_positive)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    valid = int(has_positive.sum())
    if valid == 0:
        return float("nan")
    found = hits[:, :n].any(axis=1) & has_positive
    return float(found.sum() / valid)


def recall_curve(hits: np.ndarray, has_positive: np.ndarray, max_n: int | None = None) -> np.ndarray:
    """Recall@N for N = 1..max_n (default: all retrieved columns), shape (max_n,)."""
    hits, has_positive = _check(hits, has_positive)
    max_n = hits.shape[1] if max_n is None else int(max_n)
    return np.array([recall_at_n(hits, has_positive, n) for n in range(1, max_n + 1)])


@dataclass
class PRCurve:
    """Precision and recall at each threshold on the top-1 distance (ascending thresholds)."""

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray

    @property
    def f1(self) -> np.ndarray:
        denom = self.precision + self.recall
        return np.where(denom > 0, 2.0 * self.precision * self.recall / np.where(denom > 0, denom, 1.0), 0.0)


def pr_curve(top1_dist: np.ndarray, top1_correct: np.ndarray, has_positive: np.ndarray) -> PRCurve:
    """Top-1 precision-recall curve: a query is accepted when its top-1 distance is <= the
    threshold; accepted with a correct top-1 is a TP, accepted otherwise an FP; a rejected query
    that has a positive is an FN (as OverlapTransformer evaluates).

    The thresholds are every distinct top-1 distance, so the curve is exact. Precision where
    nothing is accepted is taken as 1 (the usual convention, it only affects the start).
    """
    dist = np.asarray(top1_dist, dtype=np.float64)
    correct = np.asarray(top1_correct, dtype=bool)
    has_positive = np.asarray(has_positive, dtype=bool)
    if dist.ndim != 1 or correct.shape != dist.shape or has_positive.shape != dist.shape:
        raise ValueError(
            f"top1_dist, top1_correct, has_positive must be equal 1-D arrays, got "
            f"{dist.shape}, {correct.shape}, {has_positive.shape}"
        )
    if np.any(correct & ~has_positive):
        raise ValueError("a query without any positive cannot have a correct top-1")
    if not np.all(np.isfinite(dist)):
        raise ValueError("top1_dist must be finite")
    if dist.size == 0:
        return PRCurve(np.zeros(0), np.zeros(0), np.zeros(0))
    order = np.argsort(dist, kind="stable")
    d, c, hp = dist[order], correct[order], has_positive[order]
    tp = np.cumsum(c)
    fp = np.cumsum(~c)
    # Group equal distances: a threshold accepts all of them at once.
    last = np.r_[d[1:] != d[:-1], True]
    thr, tp, fp = d[last], tp[last], fp[last]
    accepted_pos = np.cumsum(hp)[last]
    fn = int(hp.sum()) - accepted_pos
    precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
    denom = tp + fn
    recall = np.where(denom > 0, tp / np.maximum(denom, 1), 0.0)
    return PRCurve(thr, precision.astype(np.float64), recall.astype(np.float64))


def max_f1(curve: PRCurve) -> float:
    """The best F1 over the curve's thresholds (0 for an empty curve)."""
    return float(curve.f1.max()) if curve.f1.size else 0.0


def pr_auc(curve: PRCurve) -> float:
    """Area under the precision-recall curve (trapezoids over recall, starting at recall 0 with
    the first point's precision)."""
    if curve.recall.size == 0:
        return 0.0
    r = np.r_[0.0, curve.recall]
    p = np.r_[curve.precision[0], curve.precision]
    return float(np.sum(np.diff(r) * (p[1:] + p[:-1]) * 0.5))


def summary(
    hits: np.ndarray,
    has_positive: np.ndarray,
    top1_dist: np.ndarray,
    ns: tuple[int, ...] = DEFAULT_NS,
) -> dict[str, float]:
    """The metrics JSON block: ``recall@N`` for each N, ``max_f1``, ``auc`` (fractions) and
    ``queries`` (the number of queries with a positive, the Recall@N denominator)."""
    hits, has_positive = _check(hits, has_positive)
    out: dict[str, float] = {f"recall@{n}": recall_at_n(hits, has_positive, n) for n in ns}
    curve = pr_curve(top1_dist, hits[:, 0], has_positive)
    out["max_f1"] = max_f1(curve)
    out["auc"] = pr_auc(curve)
    out["queries"] = int(has_positive.sum())
    out["queries_without_positive"] = int((~has_positive).sum())
    return out
