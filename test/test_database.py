"""DescriptorDatabase: adding entries, exclusion windows against a numpy oracle, query
limits, the descriptor name, and the database benchmark. The parts have their own files:
test_database_exact.py, test_database_indexes.py, test_database_fileformat.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.database import DescriptorDatabase, Match


def unit(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def oracle(x: np.ndarray, stamps: np.ndarray, q: np.ndarray, t: float, k: int, s: float, frames: int) -> list[int]:
    """Plain loop: rows outside both exclusion windows, sorted by exact L2 distance."""
    n = len(x)
    ok = []
    for r in range(n):
        if stamps[r] > t - s or r >= n - frames:
            continue
        ok.append((float(np.sum((x[r].astype(np.float64) - q) ** 2)), r))
    return [r for _, r in sorted(ok)[:k]]


def filled(rng: np.random.Generator, n: int = 400, d: int = 16, **kw: object) -> tuple[DescriptorDatabase, np.ndarray]:
    db = DescriptorDatabase(d, model_sha256="a" * 64, sensor="kitti", **kw)  # type: ignore[arg-type]
    x = unit(rng, n, d)
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = (i, 2 * i, 0.5)
        db.add(x[i], stamp_s=100.0 + 0.5 * i, pose=pose if i % 3 else None, signature=np.full(24, i % 256, np.uint8))
    return db, x


def test_add_assigns_ids_and_stores_entries(rng: np.random.Generator) -> None:
    db, x = filled(rng, n=50)
    assert len(db) == 50 and db.next_keyframe_id == 50
    assert list(db.keyframe_ids) == list(range(50))
    np.testing.assert_array_equal(db.descriptor(7), x[7])
    assert db.pose(3) is None and db.pose(4)[0, 3] == 4.0
    assert db.signature(9).dtype == np.uint8 and db.signature(9)[0] == 9
    assert db.add(x[0], 200.0, keyframe_id=1000) == 1000
    assert db.add(x[0], 201.0) == 1001
    with pytest.raises(ValueError, match="already"):
        db.add(x[0], 202.0, keyframe_id=1000)
    with pytest.raises(ValueError, match="shape"):
        db.add(x[0][:5], 202.0)
    with pytest.raises(ValueError, match="signature length"):
        db.add(x[0], 202.0, signature=np.zeros(3, np.uint8))
    with pytest.raises(ValueError, match="4x4"):
        db.add(x[0], 202.0, pose=np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        db.add(x[0], float("nan"))
    assert len(db) == 52  # failed adds changed nothing


@pytest.mark.parametrize("s,frames", [(0.0, 0), (30.0, 0), (0.0, 50), (30.0, 50), (5.0, 120)])
def test_exclusion_windows_match_oracle(rng: np.random.Generator, s: float, frames: int) -> None:
    db, x = filled(rng, exclude_recent_s=s, exclude_recent_frames=frames)
    stamps = db.stamps
    for t in (100.0, 130.0, 180.0, 299.5, 400.0):
        q = unit(rng, 1, x.shape[1])[0]
        got = db.query(q, t, k=7)
        want = oracle(x, stamps, q, t, 7, s, frames)
        assert [m.row for m in got] == want
        assert [m.keyframe_id for m in got] == want
        for m in got:
            assert isinstance(m, Match)
            assert m.distance == pytest.approx(np.linalg.norm(x[m.row] - q), rel=1e-5, abs=1e-6)
            assert m.stamp_s == stamps[m.row]
        assert all(a.distance <= b.distance for a, b in zip(got, got[1:]))


def test_exclusion_with_decreasing_stamps_uses_exact_mask(rng: np.random.Generator) -> None:
    d, n = 8, 300
    x = unit(rng, n, d)
    stamps = rng.uniform(0, 100, n)  # a second session with an older clock, etc.
    db = DescriptorDatabase(d, exclude_recent_s=10.0, exclude_recent_frames=20)
    db.add_batch(x, stamps)
    for t in (20.0, 55.0, 120.0):
        q = unit(rng, 1, d)[0]
        assert [m.row for m in db.query(q, t, k=5)] == oracle(x, stamps, q, t, 5, 10.0, 20)
    q = x[-1]
    assert db.query(q, 0.0, k=1, exclude=False)[0].row == n - 1


def test_query_limits_and_max_distance(rng: np.random.Generator) -> None:
    db, x = filled(rng, n=100, exclude_recent_s=0.0, exclude_recent_frames=95)
    assert len(db.query(x[0], 1e6, k=10)) == 5  # only 5 rows outside the frame window
    assert db.query(x[0], 1e6, k=3)[0].distance == pytest.approx(0.0, abs=1e-6)
    near = db.query(x[0], 1e6, k=5, max_distance=0.5)
    assert len(near) >= 1 and all(m.distance <= 0.5 for m in near)
    assert DescriptorDatabase(16).query(x[0], 0.0) == []
    with pytest.raises(ValueError):
        db.query(x[0], 0.0, k=0)


def test_localization_against_an_earlier_session(rng: np.random.Generator, tmp_path: Path) -> None:
    d = 16
    drive1 = unit(rng, 200, d)
    db = DescriptorDatabase(d, model_sha256="m")
    db.add_batch(drive1, np.arange(200) * 0.5 + 1000.0)
    db.save(tmp_path / "drive1.db")
    mapdb = DescriptorDatabase.load(tmp_path / "drive1.db", expected_model_sha256="m")
    revisit = drive1[123] + 0.01 * rng.standard_normal(d).astype(np.float32)
    # The second drive's clock starts earlier (sim time): exclusion off for localisation.
    assert mapdb.query(revisit, 5.0, k=1, exclude=False)[0].keyframe_id == 123
    assert mapdb.query(revisit, 5000.0, k=1)[0].keyframe_id == 123


def test_realistic_vectors_have_the_requested_spread(rng: np.random.Generator) -> None:
    from mptf_ros.bench.database import clustered_base, realistic_vectors

    base = clustered_base(50, 64, seed=3)
    x = realistic_vectors(base, 500, spread=0.3, seed=4)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)
    same_place = np.linalg.norm(x[:50] - x[50:100], axis=1)  # rows j and j + 50: one place
    assert np.mean(same_place) == pytest.approx(0.3, abs=0.02)
    assert np.array_equal(x, realistic_vectors(base, 500, spread=0.3, seed=4))
    with pytest.raises(ValueError):
        realistic_vectors(base, 10, spread=2.0)


def test_database_benchmark_runs_small() -> None:
    from mptf_ros.bench.database import clustered_base, run_benchmark

    rows = run_benchmark([3000], ["flat", "hnsw"], clustered_base(300, 32), 0.3, queries=30, signature_len=360, log=lambda s: None)
    assert [r["index"] for r in rows] == ["flat", "hnsw"]
    assert rows[0]["recall"] == 1.0 and rows[1]["recall"] >= 0.9
    # 32-d float32 descriptor + its int8 codes (32 B, and 8 B on 8 principal axes) + its cluster
    # member row (4 B) + 360 B signature + 3x4 float64 pose + id, stamp, flag; the codes and
    # clusters are rebuilt on load, not saved.
    assert rows[0]["mem_bytes"] == 32 * 4 + 32 + 8 + 4 + 360 + 96 + 17
    assert rows[0]["disk_bytes"] == pytest.approx(rows[0]["mem_bytes"] - 44, rel=0.05)


def test_the_descriptor_name_is_kept_and_checked(rng: np.random.Generator, tmp_path: Path) -> None:
    """One name, ``descriptor``, in the constructor, the attribute, the file and the load check."""
    from mptf_ros.database import DatabaseError, read_header

    db = DescriptorDatabase(8, descriptor="scan_context")
    assert db.descriptor_name == "scan_context"
    assert DescriptorDatabase(8, "flat", 1.0, 0, "", "scan_context").descriptor_name == "scan_context"  # positional
    x = unit(rng, 3, 8)
    db.add_batch(x, np.arange(3.0))
    path = tmp_path / "map.mptfdb"
    db.save(path)
    assert read_header(path)["descriptor"] == "scan_context"
    assert len(DescriptorDatabase.load(path, expected_descriptor="scan_context")) == 3
    with pytest.raises(DatabaseError, match="expected 'mptf'"):
        DescriptorDatabase.load(path, expected_descriptor="mptf")
    assert db.query(x[1], 0.0, k=1, exclude=False)[0].row == 1


def test_match_near_is_the_nearest_posed_entry_by_a_plain_loop(rng: np.random.Generator) -> None:
    db = DescriptorDatabase(8, model_sha256="a" * 64, sensor="kitti")
    assert db.match_near(np.ones(8, np.float32), np.zeros(2), 50.0) is None  # empty
    vectors = rng.normal(size=(40, 8)).astype(np.float32)
    xy = rng.uniform(-30, 30, (40, 2))
    for i in range(40):
        pose = np.eye(4)
        pose[:2, 3] = xy[i]
        db.add(vectors[i], 100.0 + i, pose=pose if i % 4 else None)  # every fourth without a pose
    q = rng.normal(size=8).astype(np.float32)
    for at in rng.uniform(-35, 35, (30, 2)):
        best, best_d = None, math.inf
        for i in range(40):
            d = math.hypot(*(xy[i] - at))
            if i % 4 and d < best_d:
                best, best_d = i, d
        for radius in (3.0, 100.0):
            found = db.match_near(q, at, radius)
            if best_d > radius:
                assert found is None
                continue
            assert found.keyframe_id == best and found.row == best
            assert found.distance == pytest.approx(float(np.linalg.norm(vectors[best] - q)), rel=1e-5)
            np.testing.assert_allclose(found.pose[:2, 3], xy[best])
