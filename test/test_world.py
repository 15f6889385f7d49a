"""The synthetic world: determinism, writers, revisit ground truth, sessions, realism."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from conftest import real_scan_path

from mptf_ros.sensors.pointcloud import cloud_from_msg, load_scan
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.world import (
    Kind,
    LidarModel,
    OdomDrift,
    Town,
    WorldError,
    drive,
    query_category,
    read_kitti_poses,
    read_sensor_yaml,
    revisit_pairs,
    simulate_drive,
    write_kitti,
    write_rosbag,
)
from mptf_ros.world.materials import CHANGEABLE_KINDS

SEED = 11


@pytest.fixture(scope="module")
def town() -> Town:
    return Town.generate(SEED)


def _digest(frames: list) -> str:
    h = hashlib.sha256()
    for f in frames:
        for a in (f.xyz, f.intensity, f.pose, f.odom_pose):
            h.update(np.ascontiguousarray(a).tobytes())
        h.update(str(f.stamp_ns).encode())
    return h.hexdigest()


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------ determinism
def test_same_seed_same_town_and_bytes(town: Town, tmp_path: Path) -> None:
    other = Town.generate(SEED)
    s0, s1 = town.scene(0), other.scene(0)
    assert s0.triangles.tobytes() == s1.triangles.tobytes()
    assert np.array_equal(town.raster, other.raster)
    a = simulate_drive(town, "nuscenes", frames=3)
    b = simulate_drive(other, "nuscenes", frames=3)
    assert _digest(a) == _digest(b)
    write_kitti(tmp_path / "a", a, "nuscenes")
    write_kitti(tmp_path / "b", b, "nuscenes")
    assert _tree_digest(tmp_path / "a") == _tree_digest(tmp_path / "b")
    # another seed is another town; another noise seed other scans on the same poses
    assert Town.generate(SEED + 1).scene(0).triangles.shape != s0.triangles.shape
    c = simulate_drive(town, "nuscenes", frames=3, seed=99)
    assert not np.array_equal(c[1].xyz[:100], a[1].xyz[:100])


def test_bad_input_is_refused(town: Town) -> None:
    with pytest.raises(WorldError, match="seed"):
        Town.generate(-1)
    with pytest.raises(ValueError, match="sensor"):
        simulate_drive(town, "velodyne-vlp16", frames=2)
    with pytest.raises(ValueError, match="route"):
        simulate_drive(town, frames=2, route="zigzag")
    with pytest.raises(ValueError, match="frames"):
        simulate_drive(town, frames=0)


# ------------------------------------------------------------------ writers
def test_kitti_writer_reads_back(town: Town, tmp_path: Path) -> None:
    frames = simulate_drive(town, "kitti", frames=3)
    out = write_kitti(tmp_path / "session_0", frames, SensorConfig.kitti())
    bins = sorted((out / "velodyne").glob("*.bin"))
    assert [p.name for p in bins] == ["000000.bin", "000001.bin", "000002.bin"]
    for f, p in zip(frames, bins):
        c = load_scan(p, "kitti")
        np.testing.assert_array_equal(c.xyz, f.xyz)
        np.testing.assert_array_equal(c.intensity, f.intensity)
        assert c.intensity.min() >= 0.0 and c.intensity.max() <= 1.0
    poses = read_kitti_poses(out / "poses.txt")
    np.testing.assert_allclose(poses, np.stack([f.pose for f in frames]), atol=1e-6)
    times = np.loadtxt(out / "times.txt")
    np.testing.assert_allclose(np.diff(times), 0.1, atol=1e-6)
    tr = [ln for ln in (out / "calib.txt").read_text().splitlines() if ln.startswith("Tr:")][0]
    assert np.allclose(np.array(tr.split()[1:], float).reshape(3, 4), np.eye(4)[:3])
    assert read_sensor_yaml(out) == SensorConfig.kitti()


def test_rosbag_writer_reads_back(town: Town, tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    frames = simulate_drive(town, "nuscenes", frames=4)
    out = write_rosbag(tmp_path / "session_0", frames, "nuscenes", odom_drift=OdomDrift(2.0, 0.05))
    assert (out / "metadata.yaml").exists() and list(out.glob("*.mcap"))
    seen: dict[str, list] = {"/points": [], "/odom": [], "/ground_truth": []}
    with AnyReader([out]) as reader:
        for con, stamp, raw in reader.messages():
            msg = reader.deserialize(raw, con.msgtype)
            seen[con.topic].append((stamp, msg))
    assert [len(v) for v in seen.values()] == [4, 4, 4]
    for f, (stamp, msg) in zip(frames, seen["/points"]):
        assert stamp == f.stamp_ns == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        assert msg.point_step == 20 and [fl.name for fl in msg.fields] == ["x", "y", "z", "intensity", "ring"]
        c = cloud_from_msg(msg)
        np.testing.assert_array_equal(c.xyz, f.xyz)
        np.testing.assert_array_equal(c.intensity, f.intensity)
    for f, (_, gt) in zip(frames, seen["/ground_truth"]):
        p = gt.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], f.pose[:3, 3], atol=1e-9)
    # the drifted odometry starts on the truth and leaves it
    o_first, o_last = seen["/odom"][0][1].pose.pose.position, seen["/odom"][-1][1].pose.pose.position
    assert np.allclose([o_first.x, o_first.y], frames[0].pose[:2, 3])
    assert not np.allclose([o_last.x, o_last.y], frames[-1].pose[:2, 3], atol=1e-4)


def test_rosbag_kitti_layout(town: Town, tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    frames = simulate_drive(town, "kitti", frames=1)
    out = write_rosbag(tmp_path / "bag", frames, "kitti")
    with AnyReader([out]) as reader:
        con = [c for c in reader.connections if c.topic == "/points"][0]
        _, _, raw = next(iter(reader.messages(connections=[con])))
        msg = reader.deserialize(raw, con.msgtype)
    assert msg.point_step == 22
    assert [(f.name, f.offset, f.datatype) for f in msg.fields][4:] == [("ring", 16, 4), ("time", 18, 7)]
    np.testing.assert_array_equal(cloud_from_msg(msg).xyz, frames[0].xyz)
    with pytest.raises(WorldError, match="exists"):
        write_rosbag(out, frames, "kitti")


# ------------------------------------------------------------------ drives and revisits
def test_frames_spaced_like_a_real_drive(town: Town) -> None:
    for sensor, rate in (("nuscenes", 20.0), ("kitti", 10.0)):
        poses, times = drive(town, sensor, frames=400)
        np.testing.assert_allclose(np.diff(times), 1.0 / rate)
        v = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * rate
        assert v.min() > 3.0 and v.max() < 12.5 and 6.0 < v.mean() < 11.0
        # the LiDAR rides at its mount height over the ground, z up
        ground = town.ground_height(poses[:, 0, 3], poses[:, 1, 3])
        np.testing.assert_allclose(poses[:, 2, 3] - ground, LidarModel.preset(sensor).mount_height, atol=1e-9)
        assert np.all(poses[:, 2, 2] > 0.99)


def test_revisits_in_both_directions_and_a_lane_apart(town: Town) -> None:
    poses, times = drive(town, "kitti", frames=900)
    pairs = revisit_pairs(poses, radius=9.0, min_gap_s=20.0, stamps_s=times)
    assert len(pairs) > 50
    cats = {query_category(poses[i], poses[j]) for i, j in pairs}
    assert cats == {"same_direction", "opposite_direction", "lateral_offset"}
    # brute-force oracle for the pairs
    d = np.linalg.norm(poses[:, None, :2, 3] - poses[None, :, :2, 3], axis=2)
    gap = times[:, None] - times[None, :]
    ok = (d < 9.0) & (gap >= 20.0)
    assert set(map(int, pairs[:, 0])) == set(np.nonzero(ok.any(axis=1))[0].tolist())
    for i, j in pairs:
        assert j == np.nonzero(ok[i])[0][np.argmin(d[i][ok[i]])]
    assert len(revisit_pairs(poses, 9.0, 20.0, times, nearest_only=False)) == int(ok.sum())


def test_short_keyframe_drive_has_loop_closures(town: Town) -> None:
    # what the node and replay tests use: 150 keyframes, every 10th scan of the 20 Hz stream
    poses, times = drive(town, "nuscenes", frames=150, stride=10)
    np.testing.assert_allclose(np.diff(times), 0.5)
    pairs = revisit_pairs(poses, stamps_s=times)
    assert len(pairs) >= 5
    assert "opposite_direction" in {query_category(poses[i], poses[j]) for i, j in pairs}
    full, _ = drive(town, "nuscenes", frames=1491)
    np.testing.assert_array_equal(poses, full[::10])


def test_simulate_command_writes_every_session(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app

    out = tmp_path / "town"
    args = ["simulate", "--town-seed", "5", "--sensor", "nuscenes", "--frames", "2", "--sessions", "2",
            "--format", "kitti", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    for k in (0, 1):
        d = out / f"session_{k}"
        assert sorted(p.name for p in d.iterdir()) == ["calib.txt", "poses.txt", "sensor.yaml", "times.txt", "velodyne"]
        assert len(list((d / "velodyne").glob("*.bin"))) == 2
        assert read_sensor_yaml(d) == SensorConfig.nuscenes()
    assert not np.allclose(read_kitti_poses(out / "session_0" / "poses.txt"), read_kitti_poses(out / "session_1" / "poses.txt"))
    again = CliRunner().invoke(app, args)
    assert again.exit_code != 0 and "exists" in again.output
    bad = CliRunner().invoke(app, args[:-2] + ["--out", str(tmp_path / "x"), "--format", "pcd"])
    assert bad.exit_code != 0


def test_simulate_first_session_fills_one_town_with_several_sensors(tmp_path: Path) -> None:
    """--first-session K writes session_K (day K's drive): a second call adds a session of
    another LiDAR, mount height and speed to the same town, which the synthetic reader takes."""
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app
    from mptf_ros.datasets.synthetic import read_synthetic

    out = tmp_path / "town"
    base = ["simulate", "--town-seed", "5", "--frames", "2", "--format", "kitti", "--out", str(out)]
    assert CliRunner().invoke(app, base + ["--sensor", "hdl32e"]).exit_code == 0
    res = CliRunner().invoke(app, base + ["--sensor", "vlp16", "--first-session", "1", "--mount-height", "0.6",
                                          "--speed", "1.5", "--stride", "10"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == ["session_0", "session_1"]
    seqs = read_synthetic(out)
    assert [s.sensor.name for s in seqs] == ["hdl32e", "vlp16"]
    day1, _ = drive(Town.generate(5), "vlp16", frames=2, session=1, speed=1.5, stride=10, mount_height=0.6)
    np.testing.assert_allclose(seqs[1].poses, day1, atol=1e-6)
    assert CliRunner().invoke(app, base + ["--sensor", "vlp16", "--first-session", "-1"]).exit_code != 0


def test_motion_distortion_fires_each_column_from_its_own_pose(town: Town) -> None:
    from scipy.spatial.transform import Rotation, Slerp

    f = simulate_drive(town, "kitti", frames=2, stride=40, traffic=False, motion_distortion=True)[1]
    end, _ = drive(town, "kitti", frames=2, stride=40, time_offset_s=0.1)
    model = LidarModel.kitti()
    frac = f.time * model.scan_rate_hz + 0.5 / model.azimuth_steps
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([f.pose[:3, :3], end[1][:3, :3]])))
    scene = town.scene(0)
    r = np.linalg.norm(f.xyz, axis=1)
    u = f.xyz / r[:, None]

    def range_error(rot: np.ndarray, org: np.ndarray) -> float:
        # late half of the sweep, where the car has moved most since its start
        late = frac > 0.5
        d = np.einsum("nij,nj->ni", rot[late], u[late])
        t, _ = scene.cast(org[late], d)
        ok = np.isfinite(t)
        return float(np.median(np.abs(t[ok] - r[late][ok])))

    rot_t = slerp(frac).as_matrix()
    org_t = f.pose[:3, 3] + frac[:, None] * (end[1][:3, 3] - f.pose[:3, 3])
    assert np.linalg.norm(end[1][:3, 3] - f.pose[:3, 3]) > 0.5  # the car moves during the sweep
    with_motion = range_error(rot_t, org_t)
    frozen = range_error(np.broadcast_to(f.pose[:3, :3], rot_t.shape), np.broadcast_to(f.pose[:3, 3], org_t.shape))
    assert with_motion < 0.03 and frozen > 2 * with_motion, (with_motion, frozen)


def test_query_category() -> None:
    a = np.eye(4)
    b = np.eye(4)
    b[:3, :3] = [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]
    c = np.eye(4)
    c[1, 3] = 3.2
    d = np.eye(4)
    d[0, 3] = 4.0
    assert query_category(a, b) == "opposite_direction"
    assert query_category(a, c) == "lateral_offset"
    assert query_category(a, d) == "same_direction"


def test_sessions_drive_the_same_roads(town: Town) -> None:
    from scipy.spatial import cKDTree

    p0, _ = drive(town, "kitti", frames=1500, session=0)  # more than one lap of the loop
    tree = cKDTree(p0[:, :2, 3])
    for session in (1, 2, 3):
        p1, _ = drive(town, "kitti", frames=600, session=session)
        dist, _ = tree.query(p1[:, :2, 3])
        # the other side of the same street; corners cut differently when driven in reverse
        assert np.median(dist) < 7.0 and dist.max() < 18.0
    assert float(np.dot(p0[0, :2, 0], p1[0, :2, 0])) < 0.9 or np.linalg.norm(p0[0, :3, 3] - p1[0, :3, 3]) > 5


def test_sessions_differ_only_in_cars_trees_and_signs(town: Town) -> None:
    s0, s1 = town.scene(0), town.scene(1)
    ch = town.changes(1)
    assert ch["cars_moved"] + ch["cars_new"] + ch["cars_removed"] > 0 and ch["trees_removed"] + ch["signs_removed"] > 0
    # static geometry identical; session-1 geometry is session 0 minus and plus changeable objects only
    n_static = len(town.static.tris)
    assert np.array_equal(s0.triangles[:n_static], s1.triangles[:n_static])
    # the same rays from many poses: wherever the first hit differs, a changeable object is involved
    model = LidarModel.kitti()
    dirs, _, _ = model.directions()
    poses, _ = drive(town, "kitti", frames=300)
    changeable = np.array([int(k) for k in CHANGEABLE_KINDS])
    n_diff = 0
    for pose in poses[::30]:
        o = np.broadcast_to(pose[:3, 3], dirs.shape)
        d = dirs @ pose[:3, :3].T
        t0, tri0 = s0.cast(o, d)
        t1, tri1 = s1.cast(o, d)
        diff = ~np.isclose(t0, t1, atol=1e-4, equal_nan=False) & (np.isfinite(t0) | np.isfinite(t1))
        k0 = np.where(tri0 >= 0, s0.obj_kind[s0.tri_object[np.maximum(tri0, 0)]], -1)
        k1 = np.where(tri1 >= 0, s1.obj_kind[s1.tri_object[np.maximum(tri1, 0)]], -1)
        involved = np.isin(k0, changeable) | np.isin(k1, changeable)
        assert np.all(involved[diff])
        n_diff += int(diff.sum())
    assert n_diff > 100
    same = town.scene(0)
    assert same is s0  # cached


# ------------------------------------------------------------------ realism
def _stats(xyz: np.ndarray, intensity: np.ndarray, height: float) -> dict[str, float]:
    r = np.linalg.norm(xyz, axis=1)
    m = r >= 1.0
    z = xyz[m, 2]
    return {
        "points": float(m.sum()),
        "median_range": float(np.median(r[m])),
        "ground": float(np.mean(z < -height + 0.25)),
        "int_p10": float(np.percentile(intensity[m], 10)),
        "int_p50": float(np.percentile(intensity[m], 50)),
        "int_p90": float(np.percentile(intensity[m], 90)),
        "int_unique": float(len(np.unique(intensity[m]))),
    }


@pytest.mark.parametrize("sensor", ["nuscenes", "kitti"])
def test_scans_look_like_the_real_sensor(town: Town, sensor: str) -> None:
    real = load_scan(real_scan_path(sensor), sensor)
    model = LidarModel.preset(sensor)
    rs = _stats(real.xyz, real.intensity, model.mount_height)
    frames = simulate_drive(town, sensor, frames=8, stride=80)  # 8 places spread over the loop
    sims = [_stats(f.xyz, f.intensity, model.mount_height) for f in frames]
    sim = {k: float(np.median([s[k] for s in sims])) for k in rs}
    assert abs(sim["points"] / rs["points"] - 1.0) < 0.3, (sim, rs)
    assert 0.6 < sim["median_range"] / rs["median_range"] < 1.6, (sim, rs)
    assert abs(sim["ground"] - rs["ground"]) < 0.2, (sim, rs)
    # intensities spread over the range of the preset like the real ones, not a constant
    top = model.intensity_max
    assert sim["int_unique"] > 40
    assert (sim["int_p90"] - sim["int_p10"]) / top > 0.5 * (rs["int_p90"] - rs["int_p10"]) / top
    assert 0.5 < (sim["int_p50"] + 0.01 * top) / (rs["int_p50"] + 0.01 * top) < 2.0, (sim, rs)
    # a scan holds the town's objects: ground, buildings, poles or signs, trees, cars
    kinds = set(np.concatenate([f.kind for f in frames]).tolist())
    assert {int(Kind.GROUND), int(Kind.BUILDING), int(Kind.TREE), int(Kind.CAR)} <= kinds
