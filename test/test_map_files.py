"""A saved map is a database and its keyframe clouds as one: one identity, saved clouds first
and database last, each atomically, one writer at a time; a cloud store that is not the one
the map file names is never used. Core only (no ROS): the node and the fault drive test the
stop paths."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_recognizer import drive_clouds

from mptf_ros.config import RecognizerConfig, config_from_dict
from mptf_ros.database import DescriptorDatabase, MapLock, MapLockError, read_header
from mptf_ros.recognizer import PlaceRecognizer
from mptf_ros.verification.cloud_store import MapClouds, MapError, map_clouds_folder


def mapping(path: Path, **kw) -> RecognizerConfig:  # noqa: ANN003
    return config_from_dict({"descriptor": "scan_context", "database_path": str(path), "exclude_recent_s": 20.0,
                             "exclude_recent_frames": 10, **kw})


def localization(path: Path, **kw) -> RecognizerConfig:  # noqa: ANN003
    return mapping(path, mode="localization", **kw)


def build_map(path: Path, clouds: list, **kw) -> PlaceRecognizer:  # noqa: ANN003
    rec = PlaceRecognizer.from_config(mapping(path, **kw))
    try:
        for c in clouds:
            rec.process(c)
        rec.save_database(path)
    finally:
        rec.close()
    return rec


def localise(path: Path, clouds: list, poses: list, lines: list[str] | None = None, **kw):  # noqa: ANN001, ANN003, ANN201
    """Verified top-1 candidates of ``clouds`` in the map; their position errors (m)."""
    rec = PlaceRecognizer.from_config(localization(path, **kw), log=None if lines is None else lines.append)
    try:
        out = [rec.process(c) for c in clouds]
    finally:
        rec.close()
    stamp_pose = {round(c.stamp_s, 6): T for c, T in zip(*drive_map_index(path))}
    errors = []
    for cands in out:
        if cands:
            c = cands[0]
            assert math.isfinite(c.fitness), "an unverified candidate was published in localization"
            errors.append(_error(c, stamp_pose, clouds, poses))
    return rec, errors


_MAP_DRIVES: dict[str, tuple[list, list]] = {}


def drive_map_index(path: Path):  # noqa: ANN201
    return _MAP_DRIVES[str(path)]


def _error(c, stamp_pose, clouds, poses) -> float:  # noqa: ANN001
    """Distance between the query's true pose and the pose the candidate claims for it."""
    match_pose = stamp_pose[round(c.match_stamp, 6)]
    query_pose = next(T for cl, T in zip(clouds, poses) if round(cl.stamp_s, 6) == round(c.query_stamp, 6))
    claimed = match_pose @ c.transform()
    return float(np.linalg.norm(claimed[:3, 3] - query_pose[:3, 3]))


@pytest.fixture(scope="module")
def two_towns():  # noqa: ANN201
    """Two box worlds: one lap to map, the second lap to localise, in each."""
    a = drive_clouds(laps=2, world_seed=7, side=36.0)
    b = drive_clouds(laps=2, world_seed=8, seed=4, side=36.0)
    return a, b


def test_a_map_made_again_at_the_same_path_never_uses_the_old_clouds(two_towns, tmp_path: Path) -> None:
    """The user's steps: map town A, delete the .mptfdb, map town B to the same path,
    localise in B. The old store kept A's cloud files for B's keyframe ids and verified B's
    queries against A's clouds (loops 42 m off); now B's map has its own id and store."""
    (a_clouds, _), (b_clouds, b_poses) = two_towns
    path = tmp_path / "map.mptfdb"
    lap = len(a_clouds) // 2
    build_map(path, a_clouds[:lap])
    a_id = read_header(path)["map_id"]
    path.unlink()
    _MAP_DRIVES[str(path)] = (b_clouds[:lap], b_poses[:lap])
    build_map(path, b_clouds[:lap])
    b_id = read_header(path)["map_id"]
    assert a_id != b_id
    assert sorted(p.name for p in map_clouds_folder(path).iterdir()) == [b_id]  # A's store is gone
    _, errors = localise(path, b_clouds[lap:], b_poses[lap:])
    assert len(errors) >= lap // 3 and max(errors) < 1.0, errors


def test_a_store_of_another_map_or_an_edited_one_is_never_used(two_towns, tmp_path: Path) -> None:
    """A cloud store that is not exactly the one the map file names (another map's, or the
    same map's manifest edited consistently: clouds moved 3 m and their checksums
    recomputed) is refused in one line, and in localization nothing unverified goes out."""
    (clouds, poses), _ = two_towns
    path = tmp_path / "map.mptfdb"
    lap = len(clouds) // 2
    _MAP_DRIVES[str(path)] = (clouds[:lap], poses[:lap])
    build_map(path, clouds[:lap])
    header = read_header(path)
    folder = map_clouds_folder(path) / header["map_id"]
    manifest = folder / header["clouds"]["manifest"]
    head = json.loads(manifest.read_text())
    import hashlib

    for key in head["clouds"]:  # move every cloud 3 m and make the manifest agree
        f = folder / f"keyframe_{key}.npy"
        pts = np.load(f) + np.float32([3.0, 0.0, 0.0])
        np.save(f, pts)
        head["clouds"][key]["sha256"] = hashlib.sha256(f.read_bytes()).hexdigest()
    manifest.write_text(json.dumps(head, sort_keys=True))
    with pytest.raises(MapError, match="changed after the map was saved"):
        MapClouds.open(path, header["map_id"], header["clouds"])
    lines: list[str] = []
    rec, errors = localise(path, clouds[lap:], poses[lap:], lines)
    assert errors == [] and rec.stats.unverified > 0  # matches found, none published unchecked
    said = [ln for ln in lines if "changed after the map was saved" in ln]
    assert len(said) == 1 and "not published" in said[0], lines
    manifest.write_text(json.dumps({**head, "map_id": "0" * 32}, sort_keys=True))  # another map's manifest ...
    fake = {**header["clouds"], "sha256": hashlib.sha256(manifest.read_bytes()).hexdigest()}  # ... bound as ours
    with pytest.raises(MapError, match="another map"):
        MapClouds.open(path, header["map_id"], fake)


def test_a_manifest_that_is_not_json_is_refused_in_one_line(two_towns, tmp_path: Path) -> None:
    (clouds, _), _ = two_towns
    path = tmp_path / "map.mptfdb"
    build_map(path, clouds[:20])
    header = read_header(path)
    (map_clouds_folder(path) / header["map_id"] / header["clouds"]["manifest"]).write_text("{not json")
    lines: list[str] = []
    PlaceRecognizer.from_config(localization(path), log=lines.append).close()
    refused = [ln for ln in lines if "keyframe clouds" in ln]
    assert len(refused) == 1 and "\n" not in refused[0], lines


def test_a_failed_save_leaves_the_previous_map_whole_and_the_next_start_tidies(two_towns, tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """Clouds first, database last: a save that fails after the new clouds were written
    (here the database write, as a full disk fails it) leaves the previous database with the
    previous clouds, both loadable and complete; what the failed save left is removed when the
    next writer starts."""
    (clouds, _), _ = two_towns
    path = tmp_path / "map.mptfdb"
    rec = PlaceRecognizer.from_config(mapping(path))
    try:
        for c in clouds[:20]:
            rec.process(c)
        rec.save_database(path)
        before = read_header(path)
        for c in clouds[20:30]:
            rec.process(c)

        def full_disk(*args, **kw):  # noqa: ANN002, ANN003, ANN202
            raise OSError(28, "No space left on device")

        monkeypatch.setattr("mptf_ros.database.fileformat.write_atomic", full_disk)
        with pytest.raises(OSError, match="No space"):
            rec.save_database(path)
        monkeypatch.undo()
    finally:
        rec.close()
    assert read_header(path) == before
    folder = map_clouds_folder(path) / before["map_id"]
    assert len(list(folder.glob("manifest-*.json"))) == 2  # the failed save's manifest is left over
    db = DescriptorDatabase.load(path)
    held = MapClouds.open(path, db.map_id, db.clouds)
    assert sorted(held.entries) == sorted(int(k) for k in db.keyframe_ids) and len(db) == 20
    PlaceRecognizer.from_config(mapping(path)).close()  # the next writer starts
    assert [p.name for p in folder.glob("manifest-*.json")] == [before["clouds"]["manifest"]]
    assert len(list(folder.glob("keyframe_*.npy"))) == 20


def test_a_second_writer_is_refused_with_the_holders_pid(two_towns, tmp_path: Path) -> None:
    """Two mappers on one file used to alternate (the last save won, 48 keyframes -> 23): a
    second writer is now refused at start, naming the holder; a reader is not; the lock dies
    with its holder."""
    (clouds, _), _ = two_towns
    path = tmp_path / "map.mptfdb"
    build_map(path, clouds[:20])
    code = ("import sys, time\nfrom mptf_ros.database import MapLock\n"
            "held = MapLock(sys.argv[1]).acquire()\nprint('locked', flush=True)\ntime.sleep(60)\n")
    holder = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(MapLockError, match=f"pid {holder.pid}") as refused:
            PlaceRecognizer.from_config(mapping(path))
        assert "\n" not in str(refused.value)
        PlaceRecognizer.from_config(localization(path)).close()  # readers take no lock
    finally:
        holder.kill()
        holder.wait()
    MapLock(path).acquire().release()  # the OS released the dead holder's lock
    PlaceRecognizer.from_config(mapping(path)).close()


def test_unverified_candidates_go_out_only_when_asked(two_towns, tmp_path: Path) -> None:
    """A map saved without clouds (verification off while mapping): in localization its
    matches cannot be checked, so by default none is published (counted); with
    ``publish_unverified: true`` they go out without a pose."""
    (clouds, _), _ = two_towns
    path = tmp_path / "map.mptfdb"
    lap = len(clouds) // 2
    build_map(path, clouds[:lap], verification={"icp": False})
    quiet = PlaceRecognizer.from_config(localization(path))
    loud = PlaceRecognizer.from_config(localization(path, publish_unverified=True))
    try:
        assert quiet.publish_unverified is False and loud.publish_unverified is True
        dropped = sum(len(quiet.process(c)) for c in clouds[lap:])
        published = [c for cloud in clouds[lap:] for c in loud.process(cloud)]
    finally:
        quiet.close()
        loud.close()
    assert dropped == 0 and quiet.stats.unverified > 0
    assert published and all(math.isnan(c.x) for c in published) and loud.stats.unverified == len(published)


def test_mode_defaults_yield_to_an_explicit_setting() -> None:
    assert config_from_dict({}).publish_unverified is True
    assert config_from_dict({"mode": "localization"}).publish_unverified is False
    assert config_from_dict({"mode": "localization", "publish_unverified": True}).publish_unverified is True
    from mptf_ros.config import load_config

    assert load_config(mode="localization").publish_unverified is False


def test_a_full_disk_keeps_the_previous_map(two_towns, tmp_path: Path) -> None:
    """A real full disk (a small tmpfs in a mount namespace of this user namespace): saves
    fail while the map grows, and every time the map on disk is the last complete one."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare not found")
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"no mount namespace here ({probe.stderr.decode().strip()}); make test runs in one")
    (clouds, _), _ = two_towns
    frames = tmp_path / "frames.npz"
    np.savez(frames, *[c.xyz for c in clouds[:60]])
    disk = tmp_path / "disk"
    disk.mkdir()
    script = f"""
import sys, numpy as np
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_map_files import mapping
from mptf_ros.recognizer import PlaceRecognizer
from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.database import DescriptorDatabase
from mptf_ros.verification.cloud_store import MapClouds
path = {str(disk / "map.mptfdb")!r}
data = np.load({str(frames)!r})
rec = PlaceRecognizer.from_config(mapping(path))
saved = failed = 0
for i in range(len(data.files)):
    rec.process(Cloud(xyz=data[f"arr_{{i}}"], intensity=np.zeros(len(data[f"arr_{{i}}"]), np.float32), stamp_ns=int((100 + i * 0.5) * 1e9)))
    if i % 5 == 4:
        try:
            rec.save_database(path)
            saved = len(rec.database)
        except OSError:
            failed += 1
        db = DescriptorDatabase.load(path) if saved else None
        if db is not None:
            assert len(db) == saved, (len(db), saved)
            held = MapClouds.open(path, db.map_id, db.clouds)
            assert sorted(held.entries) == sorted(int(k) for k in db.keyframe_ids)
print(saved, failed)
"""
    out = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=1200k tmpfs {disk} && "
                          f"exec {sys.executable} -c \"$0\"", script], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MPTF_CACHE_DIR": str(tmp_path / "cache")})
    assert out.returncode == 0, out.stderr[-3000:]
    saved, failed = (int(v) for v in out.stdout.split())
    assert saved > 0 and failed > 0, out.stdout  # the disk filled up part way


def test_a_map_without_an_identity_gets_one_when_mapped_into(two_towns, tmp_path: Path) -> None:
    """A map file of the first format version has no map id (simulated: an id-less file, its
    clouds in the old flat layout). Mapped into, it gets a map id; its next save keeps every
    keyframe's cloud under that id and removes the old layout, which is never used."""
    (clouds, _), _ = two_towns
    path = tmp_path / "map.mptfdb"
    build_map(path, clouds[:10])
    db = DescriptorDatabase.load(path)
    db.map_id = ""
    db.save(path, overwrite=True)  # the database as version 1 saved it: no identity, no clouds bound
    shutil.rmtree(map_clouds_folder(path))
    map_clouds_folder(path).mkdir()
    (map_clouds_folder(path) / "manifest.json").write_text("{}")  # the old flat layout
    lines: list[str] = []
    rec = PlaceRecognizer.from_config(mapping(path), log=lines.append)
    try:
        assert rec.database.map_id and any("older mptf_ros" in ln for ln in lines), lines
        for c in clouds[10:20]:
            rec.process(c)
        rec.save_database(path)
    finally:
        rec.close()
    db = DescriptorDatabase.load(path)
    assert [p.name for p in map_clouds_folder(path).iterdir()] == [db.map_id]
    held = MapClouds.open(path, db.map_id, db.clouds)
    assert sorted(held.entries) == list(range(10, 20))  # the old keyframes have no cloud: never a wrong one
