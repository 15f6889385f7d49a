"""The database file (mptf_ros.database.fileformat): save/load round trip, refusal of damaged
or foreign files, a save killed mid-write, paths that are not regular files, and byte
compatibility with the files the code before the package split wrote (test/data)."""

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
from database_golden import KINDS, MODEL_SHA256, build, golden_path
from test_database import filled, unit

from mptf_ros.database import DatabaseError, DescriptorDatabase, read_header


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


def _parts(raw: bytes) -> tuple[bytes, dict, bytes, bytes]:
    """Prefix, header, header bytes and payload of a database file."""
    import json
    import struct

    magic, n, _ = struct.unpack("<8sQ32s", raw[:48])
    return raw[:8], json.loads(raw[48 : 48 + n]), raw[48 : 48 + n], raw[48 + n :]


@pytest.mark.parametrize("kind", KINDS)
def test_a_file_written_before_the_package_split_loads(kind: str) -> None:
    """test/data holds files the single-module database wrote (test/database_golden.py): they
    load with every column and answer queries as the same database built now."""
    old = DescriptorDatabase.load(golden_path(kind), expected_model_sha256=MODEL_SHA256, expected_dim=8)
    new = build(DescriptorDatabase, kind)
    assert (old.index_type, old.descriptor_name, old.sensor, len(old)) == (kind, new.descriptor_name, new.sensor, len(new))
    assert (old.exclude_recent_s, old.exclude_recent_frames, old.next_keyframe_id) == (
        new.exclude_recent_s, new.exclude_recent_frames, new.next_keyframe_id)
    assert (old.nlist, old.nprobe, old.hnsw_m, old.ef_search, old.trained) == (
        new.nlist, new.nprobe, new.hnsw_m, new.ef_search, new.trained)
    np.testing.assert_array_equal(old.keyframe_ids, new.keyframe_ids)
    np.testing.assert_array_equal(old.stamps, new.stamps)
    np.testing.assert_array_equal(old.descriptors(), new.descriptors())
    for kf in new.keyframe_ids:
        for a, b in ((old.pose(kf), new.pose(kf)), (old.signature(kf), new.signature(kf))):
            assert (a is None and b is None) or np.array_equal(a, b)
    rng = np.random.default_rng(5)
    for q in rng.standard_normal((10, 8)).astype(np.float32):
        for exclude in (True, False):
            got = [(m.row, m.keyframe_id, m.distance) for m in old.query(q, 200.0, k=4, exclude=exclude)]
            assert got == [(m.row, m.keyframe_id, m.distance) for m in new.query(q, 200.0, k=4, exclude=exclude)]


@pytest.mark.parametrize("kind", KINDS)
def test_save_writes_the_bytes_the_single_module_database_wrote(tmp_path: Path, kind: str) -> None:
    """The same database saved now gives the golden file's bytes, but for the save time, the
    version 2 header fields (the map id, its clouds) and FAISS's own serialisation (compared
    only under the FAISS version that wrote the file)."""
    import json

    import faiss

    path = tmp_path / "map.mptfdb"
    build(DescriptorDatabase, kind).save(path)
    old_prefix, old_h, old_head, old_payload = _parts(golden_path(kind).read_bytes())
    new_prefix, new_h, new_head, new_payload = _parts(path.read_bytes())
    assert new_prefix == old_prefix == b"MPTFDB\r\n"
    assert new_head == json.dumps(new_h, sort_keys=True).encode()  # the same JSON encoding
    same_faiss = old_h["faiss_version"] == faiss.__version__
    # version 2 adds the map's identity and its clouds to the header, nothing else
    assert (new_h.pop("format_version"), old_h.pop("format_version")) == (2, 1)
    assert len(new_h.pop("map_id")) == 32 and new_h.pop("clouds") is None
    for h in (old_h, new_h):
        del h["saved_unix_s"]
        if not same_faiss:
            h.pop("faiss_version")
    if same_faiss:
        assert new_h == old_h and new_payload == old_payload
        return
    specs = {s["name"]: s for s in old_h["arrays"]}
    assert [s["name"] for s in new_h["arrays"]] == list(specs)
    for s in new_h["arrays"]:
        if s["name"] != "faiss_index":
            assert s == specs[s["name"]]
            assert new_payload[s["offset"] : s["offset"] + s["nbytes"]] == old_payload[s["offset"] : s["offset"] + s["nbytes"]]
    for h in (old_h, new_h):
        for key in ("arrays", "payload_nbytes", "payload_sha256"):
            h.pop(key)
    assert new_h == old_h
