"""Metric functions against hand-computed cases and a plain-loop oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mptf_ros.evaluation import metrics as M

# Four queries, three retrievals each; query 3 has no positive at all.
HITS = np.array(
    [
        [False, True, False],  # positive at rank 2
        [True, False, False],  # correct top-1
        [False, False, False],  # has a positive, none retrieved
        [False, False, False],  # no positive in the database
    ]
)
HAS_POS = np.array([True, True, True, False])
TOP1 = np.array([0.5, 0.1, 0.3, 0.2])


def test_recall_at_n_hand_computed() -> None:
    assert M.recall_at_n(HITS, HAS_POS, 1) == pytest.approx(1 / 3)
    assert M.recall_at_n(HITS, HAS_POS, 2) == pytest.approx(2 / 3)
    assert M.recall_at_n(HITS, HAS_POS, 3) == pytest.approx(2 / 3)
    # N beyond the retrieved columns uses all of them.
    assert M.recall_at_n(HITS, HAS_POS, 20) == pytest.approx(2 / 3)
    np.testing.assert_allclose(M.recall_curve(HITS, HAS_POS), [1 / 3, 2 / 3, 2 / 3])


def test_recall_without_any_positive_is_nan_and_bad_input_raises() -> None:
    assert math.isnan(M.recall_at_n(np.zeros((2, 3), bool), np.zeros(2, bool), 1))
    with pytest.raises(ValueError, match="without any positive"):
        M.recall_at_n(np.array([[True]]), np.array([False]), 1)
    with pytest.raises(ValueError, match="n must be"):
        M.recall_at_n(HITS, HAS_POS, 0)
    with pytest.raises(ValueError, match="has_positive"):
        M.recall_at_n(HITS, HAS_POS[:2], 1)


def test_pr_curve_hand_computed() -> None:
    # Sorted by top-1 distance: q1 (correct), q3 (wrong, no positive), q2 (wrong), q0 (wrong).
    curve = M.pr_curve(TOP1, HITS[:, 0], HAS_POS)
    np.testing.assert_allclose(curve.thresholds, [0.1, 0.2, 0.3, 0.5])
    np.testing.assert_allclose(curve.precision, [1.0, 0.5, 1 / 3, 0.25])
    np.testing.assert_allclose(curve.recall, [1 / 3, 1 / 3, 0.5, 1.0])
    assert M.max_f1(curve) == pytest.approx(0.5)
    # Trapezoids from (0, 1): 1/3 + 0 + 5/72 + 7/48.
    assert M.pr_auc(curve) == pytest.approx(79 / 144)


def test_summary_keys_and_values() -> None:
    s = M.summary(HITS, HAS_POS, TOP1, ns=(1, 2))
    assert s["recall@1"] == pytest.approx(1 / 3)
    assert s["recall@2"] == pytest.approx(2 / 3)
    assert s["max_f1"] == pytest.approx(0.5)
    assert s["auc"] == pytest.approx(79 / 144)
    assert s["queries"] == 3 and s["queries_without_positive"] == 1


def test_perfect_retrieval() -> None:
    hits = np.array([[True], [True]])
    curve = M.pr_curve(np.array([0.2, 0.4]), hits[:, 0], np.array([True, True]))
    assert M.max_f1(curve) == pytest.approx(1.0)
    assert M.pr_auc(curve) == pytest.approx(1.0)


def test_equal_distances_form_one_threshold() -> None:
    curve = M.pr_curve(np.array([0.3, 0.3, 0.1]), np.array([True, False, True]), np.array([True, True, True]))
    np.testing.assert_allclose(curve.thresholds, [0.1, 0.3])
    np.testing.assert_allclose(curve.precision, [1.0, 2 / 3])
    np.testing.assert_allclose(curve.recall, [1 / 3, 1.0])


def _pr_loop(dist: np.ndarray, correct: np.ndarray, has_pos: np.ndarray) -> tuple[list, list, list]:
    """The OverlapTransformer-style loop over thresholds: the oracle."""
    thr_out, p_out, r_out = [], [], []
    for thr in sorted(set(dist.tolist())):
        tp = fp = fn = 0
        for d, c, h in zip(dist, correct, has_pos):
            if d <= thr:
                if c:
                    tp += 1
                else:
                    fp += 1
            elif h:
                fn += 1
        thr_out.append(thr)
        p_out.append(tp / (tp + fp) if tp + fp else 1.0)
        r_out.append(tp / (tp + fn) if tp + fn else 0.0)
    return thr_out, p_out, r_out


def test_pr_curve_matches_loop_oracle(rng: np.random.Generator) -> None:
    n = 200
    has_pos = rng.random(n) < 0.8
    correct = has_pos & (rng.random(n) < 0.6)
    dist = np.round(rng.random(n), 2)  # rounded: many ties
    curve = M.pr_curve(dist, correct, has_pos)
    thr, p, r = _pr_loop(dist, correct, has_pos)
    np.testing.assert_allclose(curve.thresholds, thr)
    np.testing.assert_allclose(curve.precision, p)
    np.testing.assert_allclose(curve.recall, r)


def test_pr_curve_rejects_inconsistent_input() -> None:
    with pytest.raises(ValueError, match="correct top-1"):
        M.pr_curve(np.array([0.1]), np.array([True]), np.array([False]))
    with pytest.raises(ValueError, match="equal 1-D"):
        M.pr_curve(np.array([0.1, 0.2]), np.array([True]), np.array([True]))
    with pytest.raises(ValueError, match="finite"):
        M.pr_curve(np.array([np.nan]), np.array([False]), np.array([True]))
