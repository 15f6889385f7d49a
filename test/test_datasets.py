"""Dataset readers and their protocols: KITTI (real flat folder + benchmark layout), the LCPR
nuScenes split against brute-force oracles and on a tiny table folder, NCLT sessions written
in its layout, and rosbag2 bags written with rosbags (plus the real Ouster bags)."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA, real_scan_path

from mptf_ros.datasets import DatasetError, EvalSplit, Sequence, load_dataset
from mptf_ros.datasets.kitti import kitti_protocol, load_kitti_sequence
from mptf_ros.datasets.nclt import load_nclt_session, nclt_protocol
from mptf_ros.datasets.nuscenes import (
    lcpr_boston_split,
    lcpr_protocol,
    lcpr_zero_shot_split,
    load_nuscenes_location,
    quaternion_matrix,
)
from mptf_ros.datasets.rosbag import find_bags, load_rosbag_sequence, match_stamps
from mptf_ros.datasets.splits import (
    causal_database,
    greedy_spacing,
    query_positives,
    session_split,
    within_radius,
)
from mptf_ros.sensors.sensor_config import SensorConfig


def _no_scan(i: int):
    raise AssertionError("protocol tests never load scans")


def _seq(xy: np.ndarray, name: str = "drive", **meta) -> Sequence:
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    poses[:, :2, 3] = xy
    return Sequence(name, SensorConfig.kitti(), poses, np.arange(len(xy)) * 0.1, _no_scan, meta=dict(meta))


def _yaw(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------- KITTI


def test_kitti_real_flat_folder_lidar_poses() -> None:
    real_scan_path("kitti")
    seq = load_kitti_sequence(SHARED_DATA / "kitti00")
    assert len(seq) == 3
    assert seq.meta["frame_ids"].tolist() == [0, 5, 15]
    p = seq.positions
    dist = lambda a, b: float(np.linalg.norm(p[a] - p[b]))  # noqa: E731
    assert dist(0, 1) == pytest.approx(4.3, abs=0.05)
    assert dist(0, 2) == pytest.approx(12.9, abs=0.05)
    assert dist(1, 2) == pytest.approx(8.6, abs=0.05)
    # LiDAR poses are z up: the sensor's z axis stays vertical, the car drives along its x.
    assert np.all(seq.poses[:, 2, 2] > 0.99)
    heading = (p[2] - p[0]) / np.linalg.norm(p[2] - p[0])
    assert heading @ seq.poses[0, :3, 0] > 0.98
    np.testing.assert_allclose(seq.stamps_s, [0.0, 0.5, 1.5])
    cloud = seq[1]
    assert len(cloud) > 100_000 and cloud.stamp_ns == 500_000_000
    split = kitti_protocol(seq, gap_frames=4)
    assert split.q_idx.tolist() == [1, 2]  # frames 5 and 15 have frames older than 4 before them
    assert causal_database(seq.meta["frame_ids"], 1, 4).tolist() == [0]


def _write_kitti_scan(path: Path, rng: np.random.Generator, n: int = 50) -> np.ndarray:
    pts = rng.normal(size=(n, 4)).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    pts.tofile(path)
    return pts


def test_kitti_benchmark_layout_subset_and_errors(tmp_path: Path, rng: np.random.Generator) -> None:
    seq_dir = tmp_path / "sequences" / "03"
    # Tr: LiDAR (x forward, y left, z up) -> camera (x right, y down, z forward), plus a lever arm.
    tr = np.eye(4)
    tr[:3, :3] = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    tr[:3, 3] = [0.1, -0.2, 0.3]
    cam = np.tile(np.eye(4), (8, 1, 1))
    cam[:, 2, 3] = np.arange(8) * 2.0  # camera drives forward along its z
    (tmp_path / "poses").mkdir()
    np.savetxt(tmp_path / "poses" / "03.txt", cam[:, :3, :].reshape(8, 12))
    seq_dir.mkdir(parents=True)
    (seq_dir / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, tr[:3].ravel())) + "\n")
    np.savetxt(seq_dir / "times.txt", np.arange(8) * 0.1 + 5.0)
    written = {i: _write_kitti_scan(seq_dir / "velodyne" / f"{i:06d}.bin", rng) for i in (0, 2, 3, 7)}

    seq = load_kitti_sequence(tmp_path, "3")
    assert seq.name == "kitti-03" and len(seq) == 4
    assert seq.meta["frame_ids"].tolist() == [0, 2, 3, 7]
    np.testing.assert_allclose(seq.stamps_s, [5.0, 5.2, 5.3, 5.7])
    # The LiDAR moves along its own +x (forward), 2 m a frame, without turning.
    np.testing.assert_allclose(seq.positions, np.c_[[0, 4, 6, 14], np.zeros(4), np.zeros(4)], atol=1e-9)
    np.testing.assert_allclose(seq.poses[:, :3, :3], np.tile(np.eye(3), (4, 1, 1)), atol=1e-12)
    cloud = seq[3]
    np.testing.assert_array_equal(cloud.xyz, written[7][:, :3])
    assert cloud.stamp_ns == 5_700_000_000
    clone = pickle.loads(pickle.dumps(seq))  # DataLoader workers under spawn pickle it
    np.testing.assert_array_equal(clone[3].xyz, cloud.xyz)
    # The causal gap counts KITTI frame numbers, not positions in the subset.
    split = kitti_protocol(seq, gap_frames=2)
    assert split.q_idx.tolist() == [2, 3]  # frames 3 and 7
    assert causal_database(seq.meta["frame_ids"], 2, 2).tolist() == [0]  # frame 3: only frame 0 < 1

    _write_kitti_scan(seq_dir / "velodyne" / "000008.bin", rng)
    with pytest.raises(DatasetError, match="has no pose"):
        load_kitti_sequence(tmp_path, "03")
    with pytest.raises(DatasetError, match="neither a KITTI root"):
        load_kitti_sequence(tmp_path / "poses")


def _loop_drive() -> np.ndarray:
    """A 50 m x 30 m block driven twice, then a spur away from it: 1 m steps."""
    side = [np.c_[np.arange(50), np.zeros(50)], np.c_[np.full(30, 50), np.arange(30)],
            np.c_[50 - np.arange(50), np.full(50, 30)], np.c_[np.zeros(30), 30 - np.arange(30)]]
    block = np.concatenate(side).astype(float)
    spur = np.c_[-np.arange(1, 41), np.zeros(40)].astype(float)
    return np.concatenate([block, block + [0.0, 3.0], spur])


def test_kitti_causal_protocol_matches_oracle() -> None:
    xy = _loop_drive()
    seq = _seq(xy)
    gap = 100
    split = kitti_protocol(seq, gap_frames=gap, positive_radius=9.0)
    assert split.causal_gap_frames == gap and split.database is split.queries
    assert split.q_idx.tolist() == list(range(gap + 1, len(xy)))
    got = query_positives(split)
    for q, pos in zip(split.q_idx, got):
        oracle = [j for j in range(len(xy)) if j < q - gap and np.hypot(*(xy[j] - xy[q])) < 9.0]
        assert pos.tolist() == oracle
    # The second lap revisits the first; the first lap's late frames (within the gap) do not.
    lap = 160
    assert all(len(p) > 0 for q, p in zip(split.q_idx, got) if lap <= q < 2 * lap)
    assert all(len(p) == 0 for q, p in zip(split.q_idx, got) if q < lap - 20)


# ------------------------------------------------------------------------------ nuScenes/LCPR


def _greedy_oracle(xy: np.ndarray, spacing: float) -> list[int]:
    db = [0]
    for i in range(1, len(xy)):
        if np.min(np.linalg.norm(xy[db] - xy[i], axis=1)) > spacing:
            db.append(i)
    return db


def _random_drive(rng: np.random.Generator, n: int) -> np.ndarray:
    """A wandering drive with uneven steps (0..2 m) that keeps crossing its own path."""
    heading = np.cumsum(rng.normal(0.0, 0.3, n))
    steps = rng.uniform(0.0, 2.0, n)
    xy = np.cumsum(np.c_[np.cos(heading), np.sin(heading)] * steps[:, None], axis=0)
    return np.mod(xy, 60.0)  # fold into a 60 m square so that places are revisited


def test_lcpr_greedy_database_and_query_filter_match_oracle(rng: np.random.Generator) -> None:
    xy = _random_drive(rng, 1500)
    db = greedy_spacing(xy, 1.0)
    assert db.tolist() == _greedy_oracle(xy, 1.0)
    # Exactly 1 m away does not join (strictly farther), as LCPR's `dis > DIS_TH`.
    line = np.c_[np.arange(5.0), np.zeros(5)]
    assert greedy_spacing(line, 1.0).tolist() == [0, 2, 4]
    q = rng.uniform(-20, 80, size=(400, 2))
    brute = np.array([np.min(np.linalg.norm(xy[db] - p, axis=1)) < 9.0 for p in q])
    assert 0 < brute.sum() < len(q)
    np.testing.assert_array_equal(within_radius(q, xy[db], 9.0), brute)


def test_lcpr_boston_and_zero_shot_splits(rng: np.random.Generator) -> None:
    xy = np.concatenate([_random_drive(rng, 700), _random_drive(rng, 500) + [30.0, 0.0]])
    day = 86400.0
    stamps = np.r_[np.arange(700) * 0.5, 120 * day + np.arange(500) * 0.5] + 1.5e9
    split = lcpr_boston_split(xy, stamps, val_fraction=0.25, seed=1)
    db = split.database
    assert db.tolist() == _greedy_oracle(xy, 1.0)
    train, val, test = (split.queries[k] for k in ("train", "val", "test"))
    assert not (set(train) | set(val) | set(test)) & set(db.tolist())
    assert set(train) <= set(range(700)) and set(val) | set(test) <= set(range(700, 1200))
    assert not set(val) & set(test)
    rest = np.setdiff1d(np.arange(1200), db)
    near = {int(i) for i in rest if np.min(np.linalg.norm(xy[db] - xy[i], axis=1)) < 9.0}
    assert set(train) | set(val) | set(test) <= near
    assert set(train) == {i for i in near if i < 700}
    held = len([i for i in rest if i >= 700])
    assert len(np.setdiff1d(rest[rest >= 700], np.r_[val, test])) == held - len(val) - len(test)
    again = lcpr_boston_split(xy, stamps, val_fraction=0.25, seed=1)
    assert again.queries["val"].tolist() == val.tolist()

    son = lcpr_zero_shot_split(xy)
    assert son.database.tolist() == db.tolist()
    assert set(son.queries["test"]) == near


def _write_nuscenes(root: Path, rng: np.random.Generator) -> dict:
    """A tiny v1.0-mini: two Boston scenes (days 0 and 120) and one One-North scene, with
    LIDAR_TOP keyframes, one LIDAR_TOP sweep and one camera keyframe per sample."""
    tables: dict[str, list] = {t: [] for t in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log")}
    tables["sensor"] = [{"token": "s_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                        {"token": "s_cam", "channel": "CAM_FRONT", "modality": "camera"}]
    tables["calibrated_sensor"] = [
        {"token": "c_lidar", "sensor_token": "s_lidar", "translation": [0.9, 0.0, 1.8],
         "rotation": [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]},  # yaw +90 deg
        {"token": "c_cam", "sensor_token": "s_cam", "translation": [1.7, 0.0, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0]},
    ]
    tables["log"] = [{"token": "l_bs", "location": "boston-seaport"}, {"token": "l_son", "location": "singapore-onenorth"}]
    expected = []
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    scenes = [("scene-0001", "l_bs", 0.0, 0.0), ("scene-0002", "l_son", 0.0, 100.0), ("scene-0003", "l_bs", 120.0, 0.5)]
    for s_name, log, day, y0 in scenes:
        n = 6
        tokens = [f"{s_name}-smp{k}" for k in range(n)]
        tables["scene"].append({"token": s_name, "name": s_name, "log_token": log, "nbr_samples": n,
                                "first_sample_token": tokens[0], "last_sample_token": tokens[-1]})
        for k, tok in enumerate(tokens):
            t_us = int(1.5e15 + day * 86400e6 + k * 5e5)
            yaw = 0.3 * k
            tables["sample"].append({"token": tok, "timestamp": t_us, "scene_token": s_name,
                                     "prev": tokens[k - 1] if k else "", "next": tokens[k + 1] if k + 1 < n else ""})
            ego = {"token": f"{tok}-ego", "translation": [2.0 * k, y0, 0.1],
                   "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], "timestamp": t_us}
            tables["ego_pose"].append(ego)
            fname = f"samples/LIDAR_TOP/{s_name}__LIDAR_TOP__{t_us}.pcd.bin"
            pts = rng.normal(size=(40, 5)).astype(np.float32)
            pts.tofile(root / fname)
            for sd_tok, calib, key, file in ((f"{tok}-lidar", "c_lidar", True, fname),
                                             (f"{tok}-sweep", "c_lidar", False, "sweeps/x.pcd.bin"),
                                             (f"{tok}-cam", "c_cam", True, "samples/CAM_FRONT/x.jpg")):
                tables["sample_data"].append({"token": sd_tok, "sample_token": tok, "ego_pose_token": ego["token"],
                                              "calibrated_sensor_token": calib, "timestamp": t_us,
                                              "is_key_frame": key, "filename": file})
            expected.append((s_name, log, t_us, np.array(ego["translation"]), yaw, pts))
    (root / "v1.0-mini").mkdir()
    for name, rows in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))
    return {"frames": expected}


def test_nuscenes_tables_reader_and_lcpr_protocol(tmp_path: Path, rng: np.random.Generator) -> None:
    info = _write_nuscenes(tmp_path, rng)
    seq = load_nuscenes_location(tmp_path, "bs", versions=("v1.0-mini",))
    bs = [f for f in info["frames"] if f[1] == "l_bs"]
    assert seq.name == "nuscenes-bs" and len(seq) == len(bs) == 12
    assert seq.sensor == SensorConfig.nuscenes()
    assert list(seq.meta["scene"][:7]) == ["scene-0001"] * 6 + ["scene-0003"]
    for i, (_, _, t_us, trans, yaw, _pts) in enumerate(bs):
        r_ego = _yaw(math.degrees(yaw))
        np.testing.assert_allclose(seq.poses[i, :3, :3], r_ego @ _yaw(90.0), atol=1e-9)
        np.testing.assert_allclose(seq.poses[i, :3, 3], trans + r_ego @ [0.9, 0.0, 1.8], atol=1e-9)
        np.testing.assert_allclose(seq.meta["ego_xy"][i], trans[:2])
        assert seq.stamps_s[i] == pytest.approx(t_us * 1e-6)
    cloud = seq[7]
    np.testing.assert_array_equal(cloud.xyz, bs[7][5][:, :3])
    assert cloud.stamp_ns == bs[7][2] * 1000

    splits = {s.name: s for s in lcpr_protocol(tmp_path, versions=("v1.0-mini",))}
    assert set(splits) == {"nuscenes:bs_train", "nuscenes:bs_val", "nuscenes:bs_test", "nuscenes:son_test"}
    train, test = splits["nuscenes:bs_train"], splits["nuscenes:bs_test"]
    # Ego positions 2 m apart: scene 1 (day 0) forms the database; scene 3 drives 0.5 m beside
    # it on day 120, so its frames are held out: one validation query (25 %), five test queries.
    assert train.db_idx.tolist() == list(range(6)) and train.q_idx.tolist() == []
    val = splits["nuscenes:bs_val"].q_idx
    assert len(val) == 1 and sorted(set(test.q_idx) | set(val)) == list(range(6, 12))
    assert all(len(p) > 0 for p in query_positives(test))
    son = splits["nuscenes:son_test"]
    assert son.database.name == "nuscenes-son" and len(son.database) == 6
    only = lcpr_protocol(tmp_path, locations=("son",), splits=("son_test",), versions=("v1.0-mini",))
    assert [s.name for s in only] == ["nuscenes:son_test"]
    with pytest.raises(ValueError, match="unknown nuScenes location"):
        load_nuscenes_location(tmp_path, "paris", versions=("v1.0-mini",))
    with pytest.raises(DatasetError, match="none of"):
        load_nuscenes_location(tmp_path, "bs")
    with pytest.raises(ValueError, match="backend"):
        load_nuscenes_location(tmp_path, "bs", versions=("v1.0-mini",), backend="other")


def test_real_nuscenes_scan_through_the_tables(tmp_path: Path, rng: np.random.Generator) -> None:
    real = real_scan_path("nuscenes")
    info = _write_nuscenes(tmp_path, rng)
    son = [f for f in info["frames"] if f[1] == "l_son"]
    target = tmp_path / "samples" / "LIDAR_TOP" / f"scene-0002__LIDAR_TOP__{son[2][2]}.pcd.bin"
    target.unlink()
    target.symlink_to(real)
    seq = load_nuscenes_location(tmp_path, "singapore-onenorth", versions=("v1.0-mini",))
    cloud = seq[2]
    assert len(cloud) == 34_688 and cloud.stamp_ns == son[2][2] * 1000
    assert int((np.linalg.norm(cloud.xyz, axis=1) < 1.0).sum()) == 8_029  # the ego vehicle


def test_quaternion_matrix_is_rotation() -> None:
    q = np.array([0.3, -0.2, 0.5, 0.7])
    r = quaternion_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(quaternion_matrix([math.cos(0.5), 0, 0, math.sin(0.5)]), _yaw(math.degrees(1.0)), atol=1e-12)


# ------------------------------------------------------------------------------------ NCLT


def _write_nclt_scan(path: Path, rng: np.random.Generator, n: int = 30) -> np.ndarray:
    rec = np.zeros(n, dtype=[("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
    xyz_m = rng.uniform(-20, 20, size=(n, 3))
    for k, ax in enumerate("xyz"):
        rec[ax] = np.round((xyz_m[:, k] + 100.0) / 0.005).astype(np.uint16)
    rec["i"] = rng.integers(0, 255, n)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.tofile(path)
    return rec


def _write_nclt_session(root: Path, date: str, north: np.ndarray, east: float, yaw_deg: float,
                        rng: np.random.Generator, gt_in_root: bool = False) -> np.ndarray:
    """Ground truth at 10 Hz driving north (NED x) at 5 m/s; scans at 10 Hz offset by 30 ms,
    two of them outside the ground truth."""
    t0 = 1_326_000_000_000_000
    gt_t = t0 + np.arange(len(north)) * 100_000
    rows = np.c_[gt_t, north, np.full(len(north), east), np.full(len(north), -2.0),
                 np.zeros(len(north)), np.zeros(len(north)), np.full(len(north), math.radians(yaw_deg))]
    rows = np.r_[np.full((1, 7), np.nan), rows]  # NCLT's files start with a NaN row
    gt_dir = root / "ground_truth" if gt_in_root else root / date
    gt_dir.mkdir(parents=True, exist_ok=True)
    np.savetxt(gt_dir / f"groundtruth_{date}.csv", rows, delimiter=",", fmt="%.10f")
    scan_t = np.r_[t0 - 500_000, gt_t[:-1] + 30_000, gt_t[-1] + 400_000]
    for u in scan_t:
        _write_nclt_scan(root / date / "velodyne_sync" / f"{int(u)}.bin", rng)
    return scan_t


def test_nclt_sessions_poses_and_protocol(tmp_path: Path, rng: np.random.Generator) -> None:
    n = 40
    north = np.arange(n) * 0.5
    t_db = _write_nclt_session(tmp_path, "2012-01-08", north, east=0.0, yaw_deg=30.0, rng=rng)
    _write_nclt_session(tmp_path, "2012-02-04", north + 10.0, east=4.0, yaw_deg=30.0, rng=rng, gt_in_root=True)

    db = load_nclt_session(tmp_path, "2012-01-08")
    assert db.name == "nclt-2012-01-08" and len(db) == n - 1 and db.meta["dropped_scans"] == 2
    np.testing.assert_array_equal(db.meta["utimes"], t_db[1:-1])
    # z up: x north, y west, z up; the 30 ms offset interpolates 0.15 m further north; the
    # LiDAR sits 0.957 m above the body, which is 2 m above the NED origin.
    lever = _yaw(-30.0) @ [0.002, 0.004, 0.957]
    np.testing.assert_allclose(db.positions[:, 0], north[:-1] + 0.15 + lever[0], atol=1e-6)
    np.testing.assert_allclose(db.positions[:, 1], lever[1], atol=1e-6)
    np.testing.assert_allclose(db.positions[:, 2], 2.0 + 0.957, atol=1e-9)
    # A yaw of +30 deg in NED (towards east, clockwise from above) is -30 deg about z up.
    np.testing.assert_allclose(db.poses[:, :3, :3], np.tile(_yaw(-30.0), (n - 1, 1, 1)), atol=1e-9)
    cloud = db[0]
    assert len(cloud) == 30 and cloud.stamp_ns == int(t_db[1]) * 1000

    q = load_nclt_session(tmp_path, "2012-02-04")
    split = nclt_protocol(db, q)
    assert split.name == "nclt:2012-01-08->2012-02-04"
    assert split.db_idx.tolist() == list(range(len(db)))
    brute = [i for i in range(len(q)) if np.min(np.hypot(*(db.positions[:, :2] - q.positions[i, :2]).T)) < 9.0]
    assert split.q_idx.tolist() == brute and 0 < len(brute) < len(q)
    assert all(len(p) > 0 for p in query_positives(split))

    splits = load_dataset("nclt", tmp_path)
    assert [s.name for s in splits] == ["nclt:2012-01-08->2012-02-04"]
    assert splits[0].q_idx.tolist() == brute
    with pytest.raises(DatasetError, match="velodyne_sync"):
        load_nclt_session(tmp_path, "2013-04-05")


def test_real_nclt_scan_loads_as_a_session(tmp_path: Path) -> None:
    scan = real_scan_path("nclt")
    utime = int(scan.stem)
    (tmp_path / "2012-01-15" / "velodyne_sync").mkdir(parents=True)
    (tmp_path / "2012-01-15" / "velodyne_sync" / scan.name).symlink_to(scan)
    rows = np.array([[utime - 50_000, 1.0, 2.0, -1.0, 0.0, 0.0, 0.5], [utime + 50_000, 1.5, 2.0, -1.0, 0.0, 0.0, 0.5]])
    np.savetxt(tmp_path / "groundtruth_2012-01-15.csv", rows, delimiter=",")
    seq = load_nclt_session(tmp_path, "2012-01-15")
    assert len(seq) == 1 and seq.sensor == SensorConfig.nclt()
    np.testing.assert_allclose(seq.poses[0, :2, 3], [1.25 + 0.002 * math.cos(-0.5) - 0.004 * math.sin(-0.5),
                                                     -2.0 + 0.002 * math.sin(-0.5) + 0.004 * math.cos(-0.5)], atol=1e-6)
    cloud = seq[0]
    assert len(cloud) == 23_546 and cloud.stamp_ns == utime * 1000


# ------------------------------------------------------------------------------------ bags


def _write_bag(path: Path, rng: np.random.Generator, storage: str = "mcap", two_cloud_topics: bool = False,
               zero_quaternion_at: int | None = None) -> dict:
    """A bag with /points (10 Hz) and /odom (20 Hz); ``storage`` mcap | sqlite3 (rosbag2) or
    ros1 (a ROS 1 .bag); odometry message ``zero_quaternion_at`` with an all-zero quaternion."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    PointField, PointCloud2 = T["sensor_msgs/msg/PointField"], T["sensor_msgs/msg/PointCloud2"]

    def header(ns: int, frame: str):
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return Header(seq=0, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)

    def cloud_msg(ns: int, pts: np.ndarray):
        fields = [PointField(name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate(("x", "y", "z", "intensity"))]
        data = np.frombuffer(pts.astype("<f4").tobytes(), dtype=np.uint8)
        return PointCloud2(header=header(ns, "lidar"), height=1, width=len(pts), fields=fields, is_bigendian=False,
                           point_step=16, row_step=16 * len(pts), data=data, is_dense=True)

    def odom_msg(ns: int, x: float, yaw: float, broken: bool = False):
        G = T
        qz, qw = (0.0, 0.0) if broken else (math.sin(yaw / 2), math.cos(yaw / 2))
        pose = G["geometry_msgs/msg/Pose"](
            position=G["geometry_msgs/msg/Point"](x=x, y=1.0, z=0.5),
            orientation=G["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=qz, w=qw))
        twist = G["geometry_msgs/msg/Twist"](linear=G["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                             angular=G["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
        return T["nav_msgs/msg/Odometry"](
            header=header(ns, "odom"), child_frame_id="base_link",
            pose=G["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=G["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))

    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        bag_writer, serialize = Writer1(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        bag_writer, serialize = Writer(path, version=9, storage_plugin=plugin), ts.serialize_cdr
    t0 = 1_700_000_000_000_000_000
    clouds, odom = [], []
    with bag_writer as writer:
        c_conn = writer.add_connection("/points", PointCloud2.__msgtype__, typestore=ts)
        c2 = writer.add_connection("/points_aux", PointCloud2.__msgtype__, typestore=ts) if two_cloud_topics else None
        o_conn = writer.add_connection("/odom", T["nav_msgs/msg/Odometry"].__msgtype__, typestore=ts)
        for k in range(12):  # odometry at 20 Hz, the first 0.5 s only from k = 0
            ns = t0 + k * 50_000_000
            writer.write(o_conn, ns, serialize(odom_msg(ns, 0.2 * k, 0.1 * k, k == zero_quaternion_at), o_conn.msgtype))
            odom.append((ns, 0.2 * k, 0.1 * k))
        for k in range(7):  # clouds at 10 Hz, 10 ms after an odometry message; the last has none near
            ns = t0 + k * 100_000_000 + 10_000_000
            pts = rng.normal(size=(64, 4)).astype(np.float32)
            pts[0, 0] = np.nan  # one invalid point
            writer.write(c_conn, ns + 1000, serialize(cloud_msg(ns, pts), c_conn.msgtype))
            if c2 is not None:
                writer.write(c2, ns + 1000, serialize(cloud_msg(ns, pts), c2.msgtype))
            clouds.append((ns, pts))
    return {"clouds": clouds, "odom": odom}


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_rosbag_sequence_from_written_bag(tmp_path: Path, rng: np.random.Generator, storage: str) -> None:
    bag = tmp_path / ("drive.bag" if storage == "ros1" else "drive")
    info = _write_bag(bag, rng, storage)
    mount = (0.5, 0.0, 1.2, 0.0, 0.0, math.pi / 2)
    seq = load_rosbag_sequence(bag, sensor="kitti", lidar_to_base=mount, max_gap_s=0.02)
    assert seq.meta["cloud_topic"] == "/points" and seq.meta["odom_topic"] == "/odom"
    assert len(seq) == 6 and seq.meta["dropped_clouds"] == 1  # the 7th cloud is 110 ms past the last odometry
    for i in range(6):
        ns, pts = info["clouds"][i]
        o_ns, x, yaw = info["odom"][2 * i]
        assert abs(ns - o_ns) == 10_000_000
        assert seq.stamps_s[i] == pytest.approx(ns * 1e-9)
        r = _yaw(math.degrees(yaw))
        np.testing.assert_allclose(seq.poses[i, :3, :3], r @ _yaw(90.0), atol=1e-9)
        np.testing.assert_allclose(seq.poses[i, :3, 3], np.array([x, 1.0, 0.5]) + r @ [0.5, 0.0, 1.2], atol=1e-9)
    for i in (4, 0, 4):  # random access, repeated
        cloud = seq[i]
        np.testing.assert_array_equal(cloud.xyz, info["clouds"][i][1][1:, :3])
        np.testing.assert_array_equal(cloud.intensity, info["clouds"][i][1][1:, 3])
        assert cloud.stamp_ns == info["clouds"][i][0]
    clone = pickle.loads(pickle.dumps(seq))  # after a load: the open reader stays behind
    np.testing.assert_array_equal(clone[2].xyz, seq[2].xyz)
    cached = load_rosbag_sequence(bag, sensor="kitti", max_gap_s=0.02, in_memory=True)
    np.testing.assert_array_equal(cached[3].xyz, seq[3].xyz)


def test_replay_stream_and_dataset_reader_read_one_bag_alike(tmp_path: Path, rng: np.random.Generator) -> None:
    """``BagClouds`` (replay, slam, live bench) and ``load_rosbag_sequence`` (training,
    evaluation) share the reader, the topic rule, the pose reading and the stamp rule: the
    same clouds get the same LiDAR poses, and an odometry message with a zero quaternion is
    refused and counted by both (the dataset reader used to stop on it)."""
    from mptf_ros.datasets.rosbag import BagClouds

    bag = tmp_path / "drive"
    _write_bag(bag, rng, zero_quaternion_at=4)
    mount = (0.5, 0.0, 1.2, 0.0, 0.0, math.pi / 2)
    seq = load_rosbag_sequence(bag, sensor="kitti", lidar_to_base=mount, max_gap_s=0.02)
    stream = BagClouds(bag, odom_topic="/odom", tolerance_s=0.02, lidar_to_base=mount)
    assert seq.meta["refused_poses"] == 1 and stream.refused_poses == 1
    streamed = [(cloud, odom) for cloud, odom, _ in stream if odom is not None]
    assert len(streamed) == len(seq) == 5  # the cloud beside the refused pose and the last have none near
    for i, (cloud, odom) in enumerate(streamed):
        assert cloud.stamp_ns * 1e-9 == pytest.approx(seq.stamps_s[i])
        np.testing.assert_array_equal(odom, seq.poses[i])
        np.testing.assert_array_equal(cloud.xyz, seq[i].xyz)
    with pytest.raises(DatasetError, match="not found"):
        BagClouds(tmp_path / "nope")


def test_rosbag_topic_choice_and_errors(tmp_path: Path, rng: np.random.Generator) -> None:
    bag = tmp_path / "two"
    _write_bag(bag, rng, two_cloud_topics=True)
    with pytest.raises(ValueError, match=r"several sensor_msgs/msg/PointCloud2 topics \['/points', '/points_aux'\]"):
        load_rosbag_sequence(bag, sensor="kitti")
    seq = load_rosbag_sequence(bag, sensor="kitti", cloud_topic="/points_aux", max_gap_s=0.02)
    assert seq.meta["cloud_topic"] == "/points_aux" and len(seq) == 6
    with pytest.raises(ValueError, match="is nav_msgs/msg/Odometry, not sensor_msgs/msg/PointCloud2"):
        load_rosbag_sequence(bag, sensor="kitti", cloud_topic="/odom")
    with pytest.raises(ValueError, match="no topic '/nope'"):
        load_rosbag_sequence(bag, sensor="kitti", cloud_topic="/points", odom_topic="/nope")
    with pytest.raises(DatasetError, match="pass sensor="):
        load_rosbag_sequence(bag, cloud_topic="/points")
    with pytest.raises(DatasetError, match="within 0.001 s"):
        load_rosbag_sequence(bag, sensor="kitti", cloud_topic="/points", max_gap_s=0.001)

    # A folder of bags: the first is the database, the others query sessions.
    _write_bag(tmp_path / "zz_second", rng)
    _write_bag(tmp_path / "aa_first", rng)
    (tmp_path / "two").rename(tmp_path / "_ignored")
    (tmp_path / "_ignored" / "metadata.yaml").unlink()
    splits = load_dataset("rosbag", tmp_path, sensor="kitti", max_gap_s=0.02)
    assert [s.name for s in splits] == ["rosbag:aa_first->zz_second"]
    assert splits[0].q_idx.tolist() == list(range(6))
    one = load_dataset("rosbag", tmp_path / "aa_first", sensor="kitti", max_gap_s=0.02, gap_frames=2)
    assert one[0].causal_gap_frames == 2 and one[0].q_idx.tolist() == [3, 4, 5]


def test_match_stamps_nearest_with_gap() -> None:
    ref = np.array([0, 100, 200, 300])
    pick, ok = match_stamps(np.array([-5, 49, 50, 51, 260, 400]), ref, 40)
    assert pick.tolist() == [0, 0, 0, 1, 3, 3]
    assert ok.tolist() == [True, False, False, False, True, False]


@pytest.mark.parametrize("name", ["os0_32_bag", "os2_128_bag"])
def test_real_ouster_bag_without_odometry_is_refused(name: str) -> None:
    bag = SHARED_DATA / "ouster" / name
    if not bag.exists():
        pytest.skip(f"{bag} not present (../shared/data absent)")
    with pytest.raises(DatasetError, match=r"no nav_msgs/msg/Odometry topic.*/ouster/points \(sensor_msgs/msg/PointCloud2\)"):
        load_rosbag_sequence(bag, sensor="nuscenes")


# -------------------------------------------------------------------------------- registry


def test_registry(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown dataset 'carla'"):
        load_dataset("carla", tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset("kitti", tmp_path / "missing")
    with pytest.raises(ValueError, match="unexpected keyword"):
        load_dataset("kitti", tmp_path, colour="red")
    if (SHARED_DATA / "kitti00").exists():
        (split,) = load_dataset("kitti", SHARED_DATA / "kitti00", gap_frames=4)
        assert isinstance(split, EvalSplit) and split.causal_gap_frames == 4 and split.q_idx.tolist() == [1, 2]


def test_find_bags_natural_order(tmp_path: Path) -> None:
    for k in (10, 2, 0, 1):
        (tmp_path / f"session_{k}").mkdir()
        (tmp_path / f"session_{k}" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (tmp_path / "notes").mkdir()
    assert [p.name for p in find_bags(tmp_path)] == ["session_0", "session_1", "session_2", "session_10"]


def test_registry_synthetic_is_wired(tmp_path: Path, rng: np.random.Generator) -> None:
    for k in range(2):
        folder = tmp_path / f"session_{k}"
        for i in range(3):
            _write_kitti_scan(folder / "velodyne" / f"{i:06d}.bin", rng)
        poses = np.tile(np.eye(4)[:3], (3, 1, 1))
        poses[:, 0, 3] = np.arange(3) * 2.0 + k
        np.savetxt(folder / "poses.txt", poses.reshape(3, 12))
        np.savetxt(folder / "times.txt", np.arange(3) * 0.05)
        (folder / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
        (folder / "sensor.yaml").write_text("preset: nuscenes\n")
    (split,) = load_dataset("synthetic", tmp_path)
    assert split.database.sensor == SensorConfig.nuscenes() and len(split.queries) == 3


def test_session_split_spacing_and_unmatched(rng: np.random.Generator) -> None:
    a = _seq(np.c_[np.arange(0.0, 30.0, 0.25), np.zeros(120)], "a")
    b = _seq(np.c_[np.arange(0.0, 60.0, 0.25), np.full(240, 2.0)], "b")
    split = session_split(a, b, positive_radius=9.0, db_spacing=1.0)
    assert split.db_idx.tolist() == list(range(0, 120, 5))  # 1.25 m: the first beyond 1 m
    assert split.q_idx.tolist() == [i for i in range(240) if np.hypot(max(0.0, i * 0.25 - 28.75), 2.0) < 9.0]
    kept = session_split(a, b, drop_unmatched=False)
    assert kept.q_idx.tolist() == list(range(240))
    with pytest.raises(ValueError, match="two different"):
        session_split(a, a)
