"""The FAISS indexes (mptf_ros.database.indexes): IVF and HNSW agree with exact search, the IVF
trains itself once it has enough entries, and a database converts to another index type."""

from __future__ import annotations

import numpy as np
import pytest
from test_database import filled, unit

from mptf_ros.database import DescriptorDatabase


@pytest.mark.parametrize("kind", ["ivf", "hnsw"])
def test_approximate_indexes_agree_with_exact_on_easy_data(rng: np.random.Generator, kind: str) -> None:
    d, places, reps = 32, 200, 10
    centres = unit(rng, places, d)
    x = centres.repeat(reps, axis=0) + 0.02 * rng.standard_normal((places * reps, d)).astype(np.float32)
    stamps = np.arange(len(x), dtype=np.float64)
    exact = DescriptorDatabase(d, exclude_recent_s=100.0, exclude_recent_frames=0)
    approx = DescriptorDatabase(d, index=kind, nlist=16, nprobe=4, exclude_recent_s=100.0, exclude_recent_frames=0)
    approx.exact_below = 100  # the full queries below go through the approximate search
    exact.add_batch(x, stamps)
    for i in range(len(x)):  # one by one, as the node adds: the IVF trains itself on the way
        approx.add(x[i], stamps[i])
    assert kind != "ivf" or (approx.trained and approx.current_nlist == 16)
    qs = centres + 0.02 * rng.standard_normal(centres.shape).astype(np.float32)
    agree = sum(exact.query(q, 1e9, k=1)[0].row == approx.query(q, 1e9, k=1)[0].row for q in qs)
    assert agree / len(qs) >= 0.97
    # Early in a drive nearly everything is excluded: still the exact answer from the few rows left.
    q = qs[0]
    assert [m.row for m in approx.query(q, 130.0, k=5)] == [m.row for m in exact.query(q, 130.0, k=5)]


def test_ivf_waits_for_enough_entries(rng: np.random.Generator) -> None:
    db = DescriptorDatabase(8, index="ivf", nlist=4)
    db.add_batch(unit(rng, 159, 8), np.arange(159.0))
    assert not db.trained
    db.add(unit(rng, 1, 8)[0], 159.0)
    assert db.trained and db.current_nlist == 4


@pytest.mark.parametrize("index", ["flat", "hnsw", "ivf"])
def test_with_index_keeps_every_entry(rng: np.random.Generator, index: str) -> None:
    db, x = filled(rng, n=300, nlist=8)
    other = db.with_index(index)
    assert other.index_type == index and len(other) == len(db) and other.next_keyframe_id == db.next_keyframe_id
    np.testing.assert_array_equal(other.descriptors(), x)
    for kf in (0, 1, 2, 299):
        p, q = db.pose(kf), other.pose(kf)
        assert (p is None and q is None) or np.array_equal(p, q)
        np.testing.assert_array_equal(other.signature(kf), db.signature(kf))
    q = x[10] + 0.01
    assert [m.keyframe_id for m in other.query(q, 400.0, k=3)] == [m.keyframe_id for m in db.query(q, 400.0, k=3)]
