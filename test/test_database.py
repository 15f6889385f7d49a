"""DescriptorDatabase (SPEC 5): exclusion windows against a numpy oracle, approximate indexes,
save/load round trip, refusal of damaged or foreign files, and a save killed mid-write."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.database import DatabaseError, DescriptorDatabase, Match, read_header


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
        assert [m.index for m in got] == want
        assert [m.keyframe_id for m in got] == want
        for m in got:
            assert isinstance(m, Match)
            assert m.distance == pytest.approx(np.linalg.norm(x[m.index] - q), rel=1e-5, abs=1e-6)
            assert m.stamp_s == stamps[m.index]
        assert all(a.distance <= b.distance for a, b in zip(got, got[1:]))


def test_exclusion_with_decreasing_stamps_uses_exact_mask(rng: np.random.Generator) -> None:
    d, n = 8, 300
    x = unit(rng, n, d)
    stamps = rng.uniform(0, 100, n)  # a second session with an older clock, etc.
    db = DescriptorDatabase(d, exclude_recent_s=10.0, exclude_recent_frames=20)
    db.add_batch(x, stamps)
    for t in (20.0, 55.0, 120.0):
        q = unit(rng, 1, d)[0]
        assert [m.index for m in db.query(q, t, k=5)] == oracle(x, stamps, q, t, 5, 10.0, 20)
    q = x[-1]
    assert db.query(q, 0.0, k=1, exclude=False)[0].index == n - 1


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
    first_scale = db._int8.scale
    db.add_batch(x[n // 2 :], stamps[n // 2 :])
    assert (db._int8.scale < first_scale) == (kind == "growing_scale")
    flat = db._flat_storage()
    assert db._int8_axes is not None and db._int8_axes.dim == 64  # fitted: n >= PRINCIPAL_FIT_AT
    proved, proved_axes = 0, 0
    for i in range(40):
        src = x[rng.integers(n)]
        noise = 1e-5 if kind == "collapsed" else 0.02 * np.linalg.norm(src) / np.sqrt(d)
        q = (src + noise * rng.standard_normal(d)).astype(np.float32)
        got = db.query(q, 1e9, k=5)
        assert [m.index for m in got] == oracle(x, stamps, q, 1e9, 5, 0.0, 50)
        sel, _keep = db._selector(db.allowed_rows(1e9))
        proved += db._int8.search(q, db._xb(flat, n), 5, sel) is not None
        proved_axes += db._int8_axes.search(q, db._xb(flat, n), 5, sel) is not None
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
    from mptf_ros.database import _distances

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
    ball = db._ball
    assert ball is not None and ball.rows == n and sum(ball.sizes) == n
    xb = db._xb(db._flat_storage(), n)
    some = np.array([0, 7, n - 1])
    assert np.allclose(_distances(x[3], xb, some), np.sum((x[some] - x[3]) ** 2, axis=1), rtol=1e-5)
    for c, rows in enumerate(ball.rows_of):  # every radius bounds its rows
        assert np.all(np.linalg.norm(xb[rows] - ball.centroids[c], axis=1) <= ball.radius[c])
    answered = 0
    for i in range(40):
        src = x[rng.integers(n)]
        q = (src + 0.3 / np.sqrt(d) * rng.standard_normal(d)).astype(np.float32)
        t = float(rng.uniform(n // 2, n + 50))
        for k in (1, 5):
            got = db.query(q, t, k=k)
            assert [m.index for m in got] == oracle(x, stamps, q, t, k, 5.0, 20)
        answered += ball.search(q, xb, 5, db.allowed_rows(t)) is not None
    if kind == "revisited_places":
        assert answered >= 36
    else:
        assert answered <= 4
    # decreasing stamps: the time window becomes a row mask
    db.add(x[0], 0.0)
    x2, stamps2 = np.vstack([x, x[:1]]), np.append(stamps, 0.0)
    for i in range(10):
        q = (x[rng.integers(n)] + 0.01 * rng.standard_normal(d)).astype(np.float32)
        assert isinstance(db.allowed_rows(float(n)), np.ndarray)
        assert [m.index for m in db.query(q, float(n), k=3)] == oracle(x2, stamps2, q, float(n), 3, 5.0, 20)


def test_query_limits_and_max_distance(rng: np.random.Generator) -> None:
    db, x = filled(rng, n=100, exclude_recent_s=0.0, exclude_recent_frames=95)
    assert len(db.query(x[0], 1e6, k=10)) == 5  # only 5 rows outside the frame window
    assert db.query(x[0], 1e6, k=3)[0].distance == pytest.approx(0.0, abs=1e-6)
    near = db.query(x[0], 1e6, k=5, max_distance=0.5)
    assert len(near) >= 1 and all(m.distance <= 0.5 for m in near)
    assert DescriptorDatabase(16).query(x[0], 0.0) == []
    with pytest.raises(ValueError):
        db.query(x[0], 0.0, k=0)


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
    agree = sum(exact.query(q, 1e9, k=1)[0].index == approx.query(q, 1e9, k=1)[0].index for q in qs)
    assert agree / len(qs) >= 0.97
    # Early in a drive nearly everything is excluded: still the exact answer from the few rows left.
    q = qs[0]
    assert [m.index for m in approx.query(q, 130.0, k=5)] == [m.index for m in exact.query(q, 130.0, k=5)]


def test_ivf_waits_for_enough_entries(rng: np.random.Generator) -> None:
    db = DescriptorDatabase(8, index="ivf", nlist=4)
    db.add_batch(unit(rng, 159, 8), np.arange(159.0))
    assert not db.trained
    db.add(unit(rng, 1, 8)[0], 159.0)
    assert db.trained and db.current_nlist == 4


@pytest.mark.parametrize("kind", ["flat", "ivf", "hnsw"])
def test_save_load_round_trip(rng: np.random.Generator, tmp_path: Path, kind: str) -> None:
    db, x = filled(rng, n=400, index=kind, nlist=8)
    assert kind != "ivf" or db.trained
    path = tmp_path / "map.mptfdb"
    db.save(path)
    back = DescriptorDatabase.load(path, expected_model_sha256="a" * 64, expected_descriptor="mptf", expected_dim=16)
    assert len(back) == len(db) and back.index_type == kind and back.sensor == "kitti"
    assert back.next_keyframe_id == db.next_keyframe_id
    np.testing.assert_array_equal(back.keyframe_ids, db.keyframe_ids)
    np.testing.assert_array_equal(back.stamps, db.stamps)
    np.testing.assert_array_equal(back.descriptors(), x)
    for kf in (0, 1, 5, 399):
        p, q = db.pose(kf), back.pose(kf)
        assert (p is None and q is None) or np.array_equal(p, q)
        np.testing.assert_array_equal(back.signature(kf), db.signature(kf))
    for t in (150.0, 300.0):
        q = unit(rng, 1, 16)[0]
        assert [m.keyframe_id for m in back.query(q, t, k=5)] == [m.keyframe_id for m in db.query(q, t, k=5)]
    # Multi-session: keep mapping after a load, ids continue.
    assert back.add(x[0], 400.0) == 400
    back.save(path)
    assert len(DescriptorDatabase.load(path)) == 401
    header = read_header(path)
    assert header["count"] == 401 and header["model_sha256"] == "a" * 64 and header["index"] == kind
    # Bytes per entry on disk (16-d descriptor, 24-byte signature, pose): stays small.
    assert path.stat().st_size / 401 < 400 if kind != "hnsw" else path.stat().st_size / 401 < 800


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


def _snapshot(path: Path) -> tuple[bytes, int]:
    return path.read_bytes(), path.stat().st_mtime_ns


def test_truncated_file_is_refused_and_not_overwritten(rng: np.random.Generator, tmp_path: Path) -> None:
    db, _ = filled(rng, n=100)
    path = tmp_path / "map.db"
    db.save(path)
    full = path.read_bytes()
    for cut in (len(full) - 1, len(full) // 2, 40, 3, 0):
        path.write_bytes(full[:cut])
        before = _snapshot(path)
        with pytest.raises(DatabaseError, match="truncated|corrupt"):
            DescriptorDatabase.load(path)
        with pytest.raises(DatabaseError, match="refusing to overwrite"):
            DescriptorDatabase(16, model_sha256="a" * 64).save(path)
        assert _snapshot(path) == before
    path.write_bytes(full)
    assert len(DescriptorDatabase.load(path)) == 100


def test_flipped_byte_and_foreign_files_are_refused(rng: np.random.Generator, tmp_path: Path) -> None:
    db, _ = filled(rng, n=60)
    path = tmp_path / "map.db"
    db.save(path)
    good = path.read_bytes()
    for pos in (2, 12, 30, 60, len(good) // 2, len(good) - 1):  # magic, length, hash, header, payload
        bad = bytearray(good)
        bad[pos] ^= 0x10
        path.write_bytes(bytes(bad))
        before = _snapshot(path)
        with pytest.raises(DatabaseError):
            DescriptorDatabase.load(path)
        assert _snapshot(path) == before
    path.write_bytes(good)
    before = _snapshot(path)
    with pytest.raises(DatabaseError, match="another model"):
        DescriptorDatabase.load(path, expected_model_sha256="b" * 64)
    with pytest.raises(DatabaseError, match="scan_context"):
        DescriptorDatabase.load(path, expected_descriptor="scan_context")
    with pytest.raises(DatabaseError, match="256-d"):
        DescriptorDatabase.load(path, expected_dim=256)
    with pytest.raises(DatabaseError, match="refusing to overwrite"):
        DescriptorDatabase(16, model_sha256="b" * 64).save(path)
    assert _snapshot(path) == before
    with pytest.raises(DatabaseError, match="does not exist"):
        DescriptorDatabase.load(tmp_path / "missing.db")
    other = tmp_path / "notes.txt"
    other.write_text("not a database")
    with pytest.raises(DatabaseError, match="not an mptf_ros"):
        DescriptorDatabase.load(other)
    assert isinstance(DatabaseError("x"), ValueError)


def test_unknown_version_is_refused(rng: np.random.Generator, tmp_path: Path) -> None:
    import hashlib
    import json
    import struct

    db, _ = filled(rng, n=10)
    path = tmp_path / "map.db"
    db.save(path)
    raw = path.read_bytes()
    magic, n, _ = struct.unpack("<8sQ32s", raw[:48])
    header = json.loads(raw[48 : 48 + n])
    header["format_version"] = 99
    head = json.dumps(header).encode()
    path.write_bytes(struct.pack("<8sQ32s", magic, len(head), hashlib.sha256(head).digest()) + head + raw[48 + n :])
    with pytest.raises(DatabaseError, match="version 99"):
        DescriptorDatabase.load(path)


_SAVER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from mptf_ros.database import DescriptorDatabase
    path = sys.argv[1]
    rng = np.random.default_rng(0)
    db = DescriptorDatabase(256, model_sha256="k" * 64)
    block = rng.standard_normal((20000, 256)).astype(np.float32)
    for i in range(1000):
        db.add_batch(block, np.arange(20000) + 20000.0 * i)
        print("saving", len(db), flush=True)
        db.save(path)
        print("saved", len(db), flush=True)
    """
)


def test_kill_during_save_leaves_previous_file_loadable(tmp_path: Path) -> None:
    path = tmp_path / "big.db"
    proc = subprocess.Popen(
        [sys.executable, "-c", _SAVER, str(path)], stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1]
    )
    assert proc.stdout is not None
    saved, killed_mid_save = 0, False
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed_mid_save:
            line = proc.stdout.readline()
            assert line, "saver exited early"
            word, count = line.split()
            if word == "saved":
                saved = int(count)
            elif saved >= 40000:  # the second and later saves replace an existing file
                while time.monotonic() < deadline:  # wait for its temp file, then kill mid-write
                    if any(p.name.startswith(".big.db.tmp-") for p in tmp_path.iterdir()):
                        proc.send_signal(signal.SIGKILL)
                        killed_mid_save = True
                        break
                    time.sleep(0.0005)
    finally:
        proc.kill()
        proc.wait()
    assert killed_mid_save
    temps = [p for p in tmp_path.iterdir() if p.name != "big.db"]
    db = DescriptorDatabase.load(path, expected_model_sha256="k" * 64)
    # Killed while writing: the previous file; killed in the instant after the rename: the new one.
    assert (len(db) == saved and temps) or len(db) == saved + 20000
    for tmp in temps:
        with pytest.raises(DatabaseError):
            DescriptorDatabase.load(tmp)
    # The leftover temp file is not a database, and the next save cleans it up.
    db.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["big.db"]
    assert len(DescriptorDatabase.load(path)) == len(db)
    assert os.path.getsize(path) > 256 * 4 * len(db)


def test_realistic_vectors_have_the_requested_spread(rng: np.random.Generator) -> None:
    from mptf_ros.cli.database import clustered_base, realistic_vectors

    base = clustered_base(50, 64, seed=3)
    x = realistic_vectors(base, 500, spread=0.3, seed=4)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)
    same_place = np.linalg.norm(x[:50] - x[50:100], axis=1)  # rows j and j + 50: one place
    assert np.mean(same_place) == pytest.approx(0.3, abs=0.02)
    assert np.array_equal(x, realistic_vectors(base, 500, spread=0.3, seed=4))
    with pytest.raises(ValueError):
        realistic_vectors(base, 10, spread=2.0)


def test_database_benchmark_runs_small() -> None:
    from mptf_ros.cli.database import clustered_base, run_benchmark

    rows = run_benchmark([3000], ["flat", "hnsw"], clustered_base(300, 32), 0.3, queries=30, signature_len=360, log=lambda s: None)
    assert [r["index"] for r in rows] == ["flat", "hnsw"]
    assert rows[0]["recall"] == 1.0 and rows[1]["recall"] >= 0.9
    # 32-d float32 descriptor + its int8 codes (32 B, and 8 B on 8 principal axes) + its cluster
    # member row (4 B) + 360 B signature + 3x4 float64 pose + id, stamp, flag; the codes and
    # clusters are rebuilt on load, not saved.
    assert rows[0]["mem_bytes"] == 32 * 4 + 32 + 8 + 4 + 360 + 96 + 17
    assert rows[0]["disk_bytes"] == pytest.approx(rows[0]["mem_bytes"] - 44, rel=0.05)


def test_paths_that_are_not_regular_files_are_refused_without_hanging(rng: np.random.Generator, tmp_path: Path) -> None:
    db, _ = filled(rng, n=20)
    fifo = tmp_path / "map.mptfdb"
    os.mkfifo(fifo)
    # Opening a FIFO for reading blocks until a writer comes: it must be refused before that.
    code = textwrap.dedent(f"""
        from mptf_ros.database import DatabaseError, DescriptorDatabase
        try:
            DescriptorDatabase.load({str(fifo)!r})
        except DatabaseError as err:
            print(err)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "is a FIFO, not a regular file" in out.stdout, out.stdout + out.stderr
    with pytest.raises(DatabaseError, match="is a FIFO"):
        db.save(fifo)
    with pytest.raises(DatabaseError, match="is a directory"):
        db.save(tmp_path)


def test_a_save_through_a_symlink_replaces_its_target(rng: np.random.Generator, tmp_path: Path) -> None:
    db, _ = filled(rng, n=30)
    target = tmp_path / "maps" / "day1.mptfdb"
    target.parent.mkdir()
    link = tmp_path / "current.mptfdb"
    link.symlink_to(target)  # dangling until the first save
    db.save(link)
    assert link.is_symlink() and target.is_file()
    db.add(unit(rng, 1, 16)[0], 500.0)
    db.save(link)
    assert link.is_symlink() and len(DescriptorDatabase.load(target)) == 31 == len(DescriptorDatabase.load(link))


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
