"""Exact search in stages (mptf_ros.database.exact): the int8 codes and the clusters each
prove their answer or decline, and a database gives the same results with the stages on or off."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_database import oracle, unit

from mptf_ros.database import DescriptorDatabase
from mptf_ros.database.exact import ExactQuery, squared_distances
from mptf_ros.database.indexes import vectors_of


@pytest.mark.parametrize("kind", ["unit", "low_rank", "near_duplicates", "growing_scale", "collapsed"])
def test_exact_search_through_int8_codes_matches_oracle(rng: np.random.Generator, kind: str) -> None:
    """The flat index answers through int8 first stages (codes of the projections on 64
    principal axes, then of the whole vectors); its results must equal a plain exact scan,
    also where the error bounds fail (near duplicates), after a re-encode at a new scale (a
    later batch with larger components) and where the projected stage answers (vectors close
    to a 32-d subspace)."""
    d, n = 256, 3000
    x = unit(rng, n, d)
    if kind == "low_rank":
        x = unit(rng, n, 32) @ np.linalg.qr(rng.standard_normal((d, 32)))[0].T.astype(np.float32)
        x = (x + 0.002 * rng.standard_normal((n, d))).astype(np.float32)
    if kind == "near_duplicates":  # 10 places visited 300 times each (more than the codes fetch), 1e-3 apart
        x = np.repeat(x[:10], 300, axis=0) + 1e-3 * rng.standard_normal((n, d)).astype(np.float32)
    if kind == "growing_scale":
        x[n // 2 :] *= 1.6  # components beyond the codes' headroom: all rows re-encoded
    if kind == "collapsed":  # an untrained network: every descriptor within ~1e-4 of one vector,
        # far below the codes' step (FAISS rounds the query to int8 too)
        x = unit(rng, 1, d) + 1e-5 * rng.standard_normal((n, d)).astype(np.float32)
    stamps = np.arange(n, dtype=np.float64)
    db = DescriptorDatabase(d, exclude_recent_s=0.0, exclude_recent_frames=50)
    db.add_batch(x[: n // 2], stamps[: n // 2])
    first_scale = db._exact.int8.scale
    db.add_batch(x[n // 2 :], stamps[n // 2 :])
    assert (db._exact.int8.scale < first_scale) == (kind == "growing_scale")
    flat = db._index.flat_storage()
    stages = db._exact
    assert stages.int8_axes is not None and stages.int8_axes.dim == 64  # fitted: n >= PRINCIPAL_FIT_AT
    proved, proved_axes = 0, 0
    for _ in range(40):
        src = x[rng.integers(n)]
        noise = 1e-5 if kind == "collapsed" else 0.02 * np.linalg.norm(src) / np.sqrt(d)
        q = (src + noise * rng.standard_normal(d)).astype(np.float32)
        got = db.query(q, 1e9, k=5)
        assert [m.row for m in got] == oracle(x, stamps, q, 1e9, 5, 0.0, 50)
        query = ExactQuery(q, flat, 5, db.allowed_rows(1e9))
        proved += stages.int8.search(query) is not None
        proved_axes += stages.int8_axes.search(query) is not None
    if kind in ("near_duplicates", "collapsed"):
        assert proved < 40  # the bound cannot separate copies this close: plain scans
    else:  # the full-vector codes answer (nearly) every query
        assert proved >= (30 if kind == "growing_scale" else 40)
    if kind == "low_rank":  # the projected codes answer where the vectors live near a few axes
        assert proved_axes >= 30
    assert db.bytes_per_entry()["index"] == d + 64 + 4  # codes, projected codes, cluster member row


@pytest.mark.parametrize("kind", ["revisited_places", "unclustered"])
def test_exact_search_through_clusters_matches_oracle(rng: np.random.Generator, kind: str) -> None:
    """The first exact stage prunes k-means clusters by their radii (triangle inequality): on
    places visited again and again it answers nearly every query from a few clusters, on
    unclustered vectors it declines; results equal a plain exact scan either way, with both
    exclusion windows, with decreasing stamps (a row mask) and after rows added one by one."""
    d, places, visits = 64, 60, 50
    n = places * visits
    if kind == "revisited_places":
        centres = unit(rng, places, d)
        x = (centres[rng.permutation(np.arange(n) % places)] + 0.3 / np.sqrt(d) * rng.standard_normal((n, d))).astype(np.float32)
    else:
        x = unit(rng, n, d)
    stamps = np.arange(n, dtype=np.float64)
    db = DescriptorDatabase(d, exclude_recent_s=5.0, exclude_recent_frames=20)
    db.add_batch(x[:2500], stamps[:2500])  # the clusters are fitted at PRINCIPAL_FIT_AT = 2048
    for r in range(2500, n):  # later rows join their nearest cluster one at a time
        db.add(x[r], stamps[r])
    ball = db._exact.ball
    assert ball is not None and ball.rows == n and sum(ball.sizes) == n
    xb = vectors_of(db._index.flat_storage(), n)
    some = np.array([0, 7, n - 1])
    assert np.allclose(squared_distances(x[3], xb, some), np.sum((x[some] - x[3]) ** 2, axis=1), rtol=1e-5)
    for c, rows in enumerate(ball.rows_of):  # every radius bounds its rows
        assert np.all(np.linalg.norm(xb[rows] - ball.centroids[c], axis=1) <= ball.radius[c])
    answered = 0
    for _ in range(40):
        src = x[rng.integers(n)]
        q = (src + 0.3 / np.sqrt(d) * rng.standard_normal(d)).astype(np.float32)
        t = float(rng.uniform(n // 2, n + 50))
        for k in (1, 5):
            got = db.query(q, t, k=k)
            assert [m.row for m in got] == oracle(x, stamps, q, t, k, 5.0, 20)
        answered += ball.search(ExactQuery(q, db._index.flat_storage(), 5, db.allowed_rows(t))) is not None
    if kind == "revisited_places":
        assert answered >= 36
    else:
        assert answered <= 4
    # decreasing stamps: the time window becomes a row mask
    db.add(x[0], 0.0)
    x2, stamps2 = np.vstack([x, x[:1]]), np.append(stamps, 0.0)
    for _ in range(10):
        q = (x[rng.integers(n)] + 0.01 * rng.standard_normal(d)).astype(np.float32)
        assert isinstance(db.allowed_rows(float(n)), np.ndarray)
        assert [m.row for m in db.query(q, float(n), k=3)] == oracle(x2, stamps2, q, float(n), 3, 5.0, 20)




@pytest.mark.parametrize("kind", ["revisited_places", "low_rank", "unit", "near_duplicates"])
def test_results_are_the_same_with_the_stages_off(rng: np.random.Generator, tmp_path: Path, kind: str) -> None:
    """``exact_stages=False`` runs the plain FAISS scan alone: the same rows, ids and distances
    as through the stages, with both exclusion windows, a row mask (decreasing stamps),
    ``max_distance`` and ``candidates``, after a load (the stages are rebuilt) too."""
    d, n = 64, 2600
    if kind == "revisited_places":  # the clusters answer
        x = (unit(rng, 50, d)[rng.integers(0, 50, n)] + 0.3 / np.sqrt(d) * rng.standard_normal((n, d))).astype(np.float32)
    elif kind == "low_rank":  # the projected codes answer
        x = (unit(rng, n, 8) @ np.linalg.qr(rng.standard_normal((d, 8)))[0].T).astype(np.float32)
        x += 0.002 * rng.standard_normal((n, d)).astype(np.float32)
    elif kind == "unit":  # the codes of the whole vectors answer
        x = unit(rng, n, d)
    else:  # copies closer than the codes' step: the clusters answer, ties broken by row
        x = np.repeat(unit(rng, 5, d), n // 5, axis=0) + 1e-4 * rng.standard_normal((n, d)).astype(np.float32)
    stamps = np.arange(n, dtype=np.float64)
    staged = DescriptorDatabase(d, exclude_recent_s=5.0, exclude_recent_frames=20)
    plain = DescriptorDatabase(d, exclude_recent_s=5.0, exclude_recent_frames=20, exact_stages=False)
    for db in (staged, plain):
        db.add_batch(x[:2100], stamps[:2100])
        for r in range(2100, n):
            db.add(x[r], stamps[r])
    assert staged.exact_stages and not plain.exact_stages
    assert len(staged._exact.stages) == 3 and plain._exact.stages == []
    assert plain.bytes_per_entry()["index"] == 0 < staged.bytes_per_entry()["index"]

    def results(db: DescriptorDatabase, q: np.ndarray, t: float, **kw: object) -> list[tuple[int, int, float]]:
        return [(m.row, m.keyframe_id, m.distance) for m in db.query(q, t, **kw)]  # type: ignore[arg-type]

    def compare(queries: int) -> None:
        for _ in range(queries):
            q = (x[rng.integers(n)] + 0.3 / np.sqrt(d) * rng.standard_normal(d)).astype(np.float32)
            t = float(rng.uniform(n // 2, n + 50))
            for kw in ({"k": 1}, {"k": 5}, {"k": 3, "candidates": 20}, {"k": 5, "max_distance": 0.2}, {"k": 2, "exclude": False}):
                assert results(staged, q, t, **kw) == results(plain, q, t, **kw)

    compare(25)
    ball, axes, codes = (s.success for s in staged._exact.stages)  # the stage that answered
    assert {"revisited_places": ball > 0.5, "low_rank": ball < 0.5 < axes, "unit": max(ball, axes) < 0.5 < codes,
            "near_duplicates": max(axes, codes) < 0.5 < ball}[kind]
    for db in (staged, plain):
        db.add(x[0], 0.0)  # an older stamp: the time window becomes a row mask
    assert isinstance(staged.allowed_rows(float(n)), np.ndarray)
    compare(10)
    staged.save(tmp_path / "map.mptfdb")
    staged = DescriptorDatabase.load(tmp_path / "map.mptfdb")
    plain = DescriptorDatabase.load(tmp_path / "map.mptfdb", exact_stages=False)
    assert len(staged._exact.stages) == 3 and plain._exact.stages == []
    compare(10)
