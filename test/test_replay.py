"""Offline replay: bags of every kind, identical candidates to a direct feed, the results folder."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from test_recognizer import drive_clouds  # noqa: E402  (the tiny box-world drive)

from mptf_ros.config import RecognizerConfig, load_config
from mptf_ros.loop_candidates import FIELDS, to_rows
from mptf_ros.poses import quat_from_matrix
from mptf_ros.recognizer import PlaceRecognizer
from mptf_ros.config import CANDIDATES_TOPIC
from mptf_ros.loop_candidates import LoopCandidate, decode
from mptf_ros.replay import ReplayError, replay
from mptf_ros.sensors.pointcloud import Cloud

CFG = RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0, exclude_recent_frames=10,
                       verification={"icp": False})



def read_candidates_bag(path: str | Path) -> list[LoopCandidate]:
    """Every candidate of a bag's ``/mptf/loop_candidates`` topic (for tests and tools)."""
    from rosbags.highlevel import AnyReader

    out: list[LoopCandidate] = []
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if c.topic == CANDIDATES_TOPIC]
        for conn, _, raw in reader.messages(connections=conns):
            out += decode(reader.deserialize(raw, conn.msgtype))
    return out

def _typestore(ros1: bool):  # noqa: ANN202
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)


def _header(T, stamp_ns: int, frame: str, ros1: bool):  # noqa: ANN001, ANN202
    stamp = T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    if ros1:
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def cloud_msg(T, cloud: Cloud, ros1: bool, malformed: bool = False):  # noqa: ANN001, ANN202
    buf = np.empty((len(cloud), 4), dtype="<f4")
    buf[:, :3], buf[:, 3] = cloud.xyz, cloud.intensity
    data = buf.reshape(-1).view(np.uint8)
    if malformed:
        data = data[:-5]  # data length not matching width * point_step
    F = T["sensor_msgs/msg/PointField"]
    fields = [F(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(["x", "y", "z", "intensity"])]
    return T["sensor_msgs/msg/PointCloud2"](
        header=_header(T, cloud.stamp_ns, "lidar", ros1), height=1, width=len(cloud), fields=fields,
        is_bigendian=False, point_step=16, row_step=16 * len(cloud), data=data, is_dense=True)


def odom_msg(T, stamp_ns: int, pose: np.ndarray, ros1: bool):  # noqa: ANN001, ANN202
    qx, qy, qz, qw = quat_from_matrix(pose[:3, :3])
    P = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))
    cov = np.zeros(36)
    tw = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                      angular=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0))
    return T["nav_msgs/msg/Odometry"](
        header=_header(T, stamp_ns, "map", ros1), child_frame_id="lidar",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=tw, covariance=cov))


def write_bag(path: Path, clouds: list[Cloud], poses: list[np.ndarray] | None, kind: str = "mcap",
              second_cloud_topic: bool = False, malformed_every: int = 0) -> Path:
    """A bag with /points (+ /ground_truth) written with rosbags: kind mcap | sqlite3 | ros1."""
    ros1 = kind == "ros1"
    ts = _typestore(ros1)
    T = ts.types
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3)
    pc2, odom = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry"
    with writer:
        c_pts = writer.add_connection("/points", pc2, typestore=ts)
        c_two = writer.add_connection("/points_front", pc2, typestore=ts) if second_cloud_topic else None
        c_gt = writer.add_connection("/ground_truth", odom, typestore=ts) if poses is not None else None
        for i, cloud in enumerate(clouds):
            bad = malformed_every > 0 and i % malformed_every == malformed_every - 1
            writer.write(c_pts, cloud.stamp_ns, ser(cloud_msg(T, cloud, ros1, bad), pc2))
            if c_two is not None:
                writer.write(c_two, cloud.stamp_ns, ser(cloud_msg(T, cloud, ros1), pc2))
            if c_gt is not None:
                writer.write(c_gt, cloud.stamp_ns, ser(odom_msg(T, cloud.stamp_ns, poses[i], ros1), odom))
    return path


@pytest.fixture(scope="module")
def drive():  # noqa: ANN201
    return drive_clouds(laps=2, side=36.0)


@pytest.fixture(scope="module")
def mcap_bag(drive, tmp_path_factory) -> Path:  # noqa: ANN001
    clouds, poses = drive
    return write_bag(tmp_path_factory.mktemp("bags") / "drive", clouds, poses)


def same_rows(a, b) -> None:  # noqa: ANN001
    ra, rb = to_rows(a), to_rows(b)
    assert ra.shape == rb.shape
    np.testing.assert_array_equal(np.nan_to_num(ra, nan=-999.0), np.nan_to_num(rb, nan=-999.0))


@pytest.fixture(scope="module")
def direct(drive):  # noqa: ANN001, ANN201
    clouds, _ = drive
    rec = PlaceRecognizer.from_config(CFG)
    return [c for cloud in clouds for c in rec.process(cloud)]


@pytest.fixture(scope="module")
def replayed(mcap_bag: Path, tmp_path_factory):  # noqa: ANN201
    return replay(mcap_bag, CFG, tmp_path_factory.mktemp("replay") / "out", output_bag=True, progress=False)


def test_replay_equals_feeding_the_recognizer_directly(direct, replayed) -> None:  # noqa: ANN001
    assert len(direct) > 10
    same_rows(replayed.candidates, direct)
    same_rows(read_candidates_bag(replayed.out_dir / "candidates_bag"), direct)


def test_results_folder(drive, replayed) -> None:  # noqa: ANN001
    clouds, _ = drive
    out = replayed.out_dir
    with (out / "candidates.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == FIELDS and len(rows) - 1 == len(replayed.candidates)
    assert float(rows[1][FIELDS.index("distance")]) == pytest.approx(replayed.candidates[0].distance)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["topic"] == "/points" and summary["ground_truth_topic"] == "/ground_truth"
    assert summary["keyframes"] == summary["clouds"] == len(clouds)
    assert summary["output_bag"].endswith("candidates_bag")
    ev = summary["evaluation"]
    assert ev["poses_from"] == "ground_truth"
    assert ev["precision"] >= 0.9 and ev["recall"] >= 0.5 and ev["keyframes_with_revisit"] >= len(clouds) // 3
    assert (out / "trajectory.png").stat().st_size > 10_000
    # the preset actually used (the box world fits no sensor: Scan Context takes the
    # nuScenes preset's ranges, and says so)
    assert summary["sensor"] == "nuscenes" and "could not be told" in summary["sensor_detection"]
    assert load_config(out / "config.yaml") == CFG.replace(sensor="nuscenes")


@pytest.mark.parametrize("kind", ["sqlite3", "ros1"])
def test_db3_and_ros1_bags_give_the_same_candidates(drive, direct, tmp_path: Path, kind: str) -> None:  # noqa: ANN001
    clouds, poses = drive
    bag = write_bag(tmp_path / ("drive.bag" if kind == "ros1" else "drive"), clouds, poses, kind)
    same_rows(replay(bag, CFG, progress=False).candidates, direct)


def test_topics_are_listed_and_malformed_clouds_skipped(drive, tmp_path: Path) -> None:  # noqa: ANN001
    clouds, _ = drive
    bag = write_bag(tmp_path / "two", clouds[:8], None, second_cloud_topic=True, malformed_every=4)
    with pytest.raises(ReplayError, match="/points, /points_front"):
        replay(bag, CFG, progress=False)
    with pytest.raises(ReplayError, match="no topic '/nope'"):
        replay(bag, CFG, topic="/nope", progress=False)
    result = replay(bag, CFG, tmp_path / "out", topic="/points", progress=False)
    assert result.summary["malformed_clouds"] == 2 and result.summary["clouds"] == 6
    assert "expected row_step" in result.summary["malformed_examples"][0]
    assert result.summary["evaluation"] is None and not (tmp_path / "out" / "trajectory.png").exists()
    with pytest.raises(ReplayError, match="not found"):
        replay(tmp_path / "missing", CFG, progress=False)


def test_cli_replay(drive, tmp_path: Path) -> None:  # noqa: ANN001
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app

    clouds, poses = drive
    bag = write_bag(tmp_path / "short", clouds[:30], poses[:30])
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("exclude_recent_s: 20.0\nexclude_recent_frames: 10\nverification:\n  icp: false\n")
    res = CliRunner().invoke(app, ["replay", str(bag), "--descriptor", "scan_context", "--config", str(cfg),
                                   "--out", str(tmp_path / "o"), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "top-1 precision" in res.output and "30 keyframes" in res.output
    assert (tmp_path / "o" / "candidates.csv").exists()
    res = CliRunner().invoke(app, ["replay", str(bag), "--model", str(tmp_path / "none.pt"), "--out", str(tmp_path / "p")])
    assert res.exit_code == 2 and "not found" in res.output


def test_demo_on_the_synthetic_world(tmp_path: Path) -> None:
    """The demo path on a short world drive: the cached bag is replayed and the loop closures
    are printed against the ground truth (that a replay gives what feeding the recognizer
    directly gives is test_replay_equals_feeding_the_recognizer_directly)."""
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app
    from mptf_ros.cli.replay import demo_frames
    from mptf_ros.sensors.sensor_config import SensorConfig
    from mptf_ros.world import write_rosbag

    frames = demo_frames(140)  # revisits start after about 110 frames
    write_rosbag(tmp_path / "demo_bag", frames, SensorConfig.nuscenes())
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--descriptor", "scan_context", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "using the cached demo bag" in res.output and "TRUE" in res.output and "FALSE" not in res.output
    assert f"plot: {tmp_path / 'results' / 'trajectory.png'}" in res.output
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert summary["evaluation"]["true_positives"] >= 1 and summary["evaluation"]["precision"] == 1.0
    assert len(list(csv.reader((tmp_path / "results" / "candidates.csv").open()))) - 1 == summary["candidates"]


def test_replay_writes_the_optimised_trajectory(tmp_path: Path) -> None:
    """Drifting odometry (a yaw-rate bias) plus GICP-verified loops: the pose graph written by
    the replay lies closer to the ground truth than the odometry does."""
    from conftest import ate_rmse
    from mptf_ros.poses import pose_from_xyzrpy

    clouds, poses = drive_clouds(laps=2)
    odom, bias = [poses[0]], pose_from_xyzrpy([0, 0, 0, 0, 0, 0.004])
    for a, b in zip(poses[:-1], poses[1:]):
        odom.append(odom[-1] @ np.linalg.inv(a) @ b @ bias)
    ros = _typestore(False)
    T = ros.types
    from rosbags.rosbag2 import Writer

    bag = tmp_path / "drift"
    with Writer(bag, version=9) as writer:
        pc2, od = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry"
        c_pts = writer.add_connection("/points", pc2, typestore=ros)
        c_odom = writer.add_connection("/odom", od, typestore=ros)
        c_gt = writer.add_connection("/ground_truth", od, typestore=ros)
        for cloud, o, g in zip(clouds, odom, poses):
            writer.write(c_pts, cloud.stamp_ns, ros.serialize_cdr(cloud_msg(T, cloud, False), pc2))
            writer.write(c_odom, cloud.stamp_ns, ros.serialize_cdr(odom_msg(T, cloud.stamp_ns, o, False), od))
            writer.write(c_gt, cloud.stamp_ns, ros.serialize_cdr(odom_msg(T, cloud.stamp_ns, g, False), od))
    cfg = RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0, exclude_recent_frames=10)
    result = replay(bag, cfg, tmp_path / "out", odom_topic="/odom", gt_topic="/ground_truth", progress=False)
    assert sum(c.has_pose for c in result.candidates) >= 5
    tum = np.loadtxt(result.out_dir / "optimized_trajectory.tum")
    assert tum.shape[1] == 8 and np.all(np.diff(tum[:, 0]) > 0)
    gt_at = {round(c.stamp_s, 3): p for c, p in zip(clouds, poses)}
    od_at = {round(c.stamp_s, 3): p for c, p in zip(clouds, odom)}
    stamps = [round(t, 3) for t in tum[:, 0]]
    est = {i: np.eye(4) for i in range(len(stamps))}
    for i, row in enumerate(tum):
        est[i][:3, 3] = row[1:4]
    truth = {i: gt_at[t] for i, t in enumerate(stamps)}
    odo = {i: od_at[t] for i, t in enumerate(stamps)}
    assert ate_rmse(est, truth) < 0.5 * ate_rmse(odo, truth)
    assert json.loads((result.out_dir / "summary.json").read_text())["optimized_trajectory"].endswith(".tum")


def test_replay_skips_and_counts_clouds_it_cannot_process(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """A cloud of points all at the origin used to kill ``mptf replay`` with the network (an
    int64 sum in the NDT view) and write nothing; now it is skipped as sparse. A cloud that
    makes a step raise is skipped and counted, and the replay goes on."""
    from mptf_ros.descriptors.scan_context import ScanContextDescriptor
    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript
    from mptf_ros.sensors.sensor_config import SensorConfig

    clouds, poses = drive
    zeros = Cloud(np.zeros((5000, 3), np.float32), np.zeros(5000, np.float32), stamp_ns=clouds[3].stamp_ns)
    bag = write_bag(tmp_path / "zeros", [*clouds[:3], zeros, *clouds[4:12]], poses[:12])
    model = tmp_path / "tiny.pt"
    export_torchscript(MPTFNet(ModelConfig.small()).eval(), model, SensorConfig.nuscenes())
    cfg = RecognizerConfig(descriptor="mptf", model_path=str(model), device="cpu", sensor="nuscenes",
                           verification={"icp": False})
    result = replay(bag, cfg, tmp_path / "out", progress=False)
    assert result.summary["skipped_sparse"] == 1 and result.summary["keyframes"] == 11
    assert (tmp_path / "out" / "candidates.csv").exists()

    class Failing(ScanContextDescriptor):
        def project(self, cloud: Cloud):  # noqa: ANN201
            if cloud.stamp_ns in (clouds[5].stamp_ns, clouds[7].stamp_ns):
                raise RuntimeError("this step broke")
            return super().project(cloud)

    from mptf_ros.database import DescriptorDatabase

    descriptor = Failing()
    rec = PlaceRecognizer(descriptor, DescriptorDatabase(descriptor.dim, descriptor=descriptor.name))
    result = replay(bag, CFG, tmp_path / "out2", progress=False, recognizer=rec)
    assert result.summary["failed_clouds"] == 2 and result.summary["keyframes"] == 11
    assert result.summary["inserted"] == 9 and "RuntimeError: this step broke" in result.summary["failure_examples"][0]
    assert json.loads((tmp_path / "out2" / "summary.json").read_text())["failed_clouds"] == 2


def test_replay_saves_the_map_for_a_second_day(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """``database_path`` with ``mode: mapping`` used to be ignored by replay: no file, no
    message. Day 1 maps, day 2 localises in the saved map."""
    clouds, poses = drive
    lap = len(clouds) // 2
    day1 = write_bag(tmp_path / "day1", clouds[:lap], poses[:lap])
    path = tmp_path / "maps" / "town.mptfdb"
    cfg = CFG.replace(database_path=str(path))
    result = replay(day1, cfg, tmp_path / "o1", progress=False)
    assert path.is_file() and result.summary["database_saved"] == str(path)
    from mptf_ros.database import DescriptorDatabase

    assert len(DescriptorDatabase.load(path)) == lap
    later = [Cloud(c.xyz, c.intensity, stamp_ns=c.stamp_ns + 86_400_000_000_000) for c in clouds[lap:]]
    day2 = write_bag(tmp_path / "day2", later, poses[lap:])
    result = replay(day2, cfg.replace(mode="localization"), tmp_path / "o2", progress=False)
    assert result.summary["keyframes_with_candidates"] >= lap // 2
    assert len(DescriptorDatabase.load(path)) == lap  # localisation never writes the map


def test_non_finite_odometry_is_refused_and_counted(drive, tmp_path: Path) -> None:  # noqa: ANN001
    clouds, poses = drive
    bad = [p.copy() for p in poses[:20]]
    bad[4][0, 3] = np.nan
    bag = write_bag(tmp_path / "nan_gt", clouds[:20], bad)
    result = replay(bag, CFG, progress=False)
    assert result.summary["refused_poses"] == 1 and result.summary["keyframes"] == 20


def test_replay_at_a_rate_goes_through_the_live_pipeline(drive, direct, mcap_bag: Path, tmp_path: Path) -> None:  # noqa: ANN001
    clouds, _ = drive
    result = replay(mcap_bag, CFG, tmp_path / "out", progress=False, rate=50.0)
    s = result.summary
    assert s["rate"] == 50.0 and s["clouds_in_bag"] == len(clouds)
    assert s["clouds"] + s["dropped"] == len(clouds)  # every cloud described or dropped
    assert s["latency_ms_median"] is not None and s["latency_ms_p95"] >= s["latency_ms_median"]
    assert s["verification_dropped"] == 0  # no verifier (icp off): nothing waits
    if s["dropped"] == 0:
        same_rows(result.candidates, direct)
    with pytest.raises(ReplayError, match="--rate must be a positive number"):
        replay(mcap_bag, CFG, progress=False, rate=0.0)


def test_localisation_in_a_saved_map_is_verified_and_graded(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """Day 1 maps with verification on: the keyframe clouds are saved beside the map. Day 2
    localises: candidates into the loaded map carry a GICP pose (they used to go out with NaN),
    and --map-bag grades them against both days' ground truth."""
    clouds, poses = drive
    lap = len(clouds) // 2
    day1 = write_bag(tmp_path / "day1", clouds[:lap], poses[:lap])
    path = tmp_path / "town.mptfdb"
    cfg = CFG.replace(database_path=str(path), verification={"icp": True})
    replay(day1, cfg, progress=False)
    from test_node_stops import map_is_whole

    assert map_is_whole(path) == lap
    later = [Cloud(c.xyz, c.intensity, stamp_ns=c.stamp_ns + 86_400_000_000_000) for c in clouds[lap:]]
    day2 = write_bag(tmp_path / "day2", later, poses[lap:])
    result = replay(day2, cfg.replace(mode="localization"), tmp_path / "o2", progress=False, map_bag=day1)
    ev = result.summary["evaluation"]
    assert ev["precision"] == 1.0 and ev["recall"] >= 0.8, ev
    assert ev["true_with_pose"] >= 0.8 * ev["true_positives"] and ev["translation_error_median_m"] < 0.3, ev
    assert all(c.has_pose for c in result.candidates[:5])
    # a damaged cloud file is never used: that keyframe's candidates cannot be verified, and
    # go out without a pose only when asked (publish_unverified; the localization default is not to)
    from mptf_ros.database import read_header

    victim = int(result.candidates[0].match_id)
    (tmp_path / "town.mptfdb.clouds" / read_header(path)["map_id"] / f"keyframe_{victim}.npy").write_bytes(b"broken")
    asked = {round(c.query_stamp, 6) for c in result.candidates if int(c.match_id) == victim}
    picked = [i for i, c in enumerate(later) if round(c.stamp_s, 6) in asked]
    assert picked
    day2_victims = write_bag(tmp_path / "day2_victims", [later[i] for i in picked], [poses[lap + i] for i in picked])
    quiet = replay(day2_victims, cfg.replace(mode="localization", publish_unverified=False), progress=False, map_bag=day1)
    assert not any(int(c.match_id) == victim for c in quiet.candidates) and quiet.summary["unverified"] >= 1
    assert all(c.has_pose for c in quiet.candidates)
    loud = replay(day2_victims, cfg.replace(mode="localization", publish_unverified=True), progress=False, map_bag=day1)
    hit = [c for c in loud.candidates if int(c.match_id) == victim]
    assert hit and not any(c.has_pose for c in hit) and loud.summary["unverified"] >= len(hit)


def test_an_initial_pose_starts_the_localisation_where_the_descriptor_finds_nothing(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """Under a descriptor threshold no match passes, day 2 is never localised; told where it
    starts (--initial-pose truth, as the node's initial_pose_topic) and with odometry, it is
    tracked through the map at precision 1. Bad initial poses are refused in one line."""
    clouds, poses = drive
    lap = len(clouds) // 2
    day1 = write_bag(tmp_path / "day1", clouds[:lap], poses[:lap])
    cfg = CFG.replace(database_path=str(tmp_path / "town.mptfdb"), verification={"icp": True})
    replay(day1, cfg, progress=False, odom_topic="/ground_truth")  # the map's keyframes need poses
    later = [Cloud(c.xyz, c.intensity, stamp_ns=c.stamp_ns + 86_400_000_000_000) for c in clouds[lap:]]
    day2 = write_bag(tmp_path / "day2", later, poses[lap:])
    tight = cfg.replace(mode="localization", distance_threshold=1e-6)
    lost = replay(day2, tight, progress=False, map_bag=day1, odom_topic="/ground_truth")
    assert lost.summary["evaluation"]["true_positives"] == 0
    told = replay(day2, tight, progress=False, map_bag=day1, odom_topic="/ground_truth", initial_pose="truth")
    ev = told.summary["evaluation"]
    assert ev["precision"] == 1.0 and ev["recall"] >= 0.9, ev
    assert told.summary["initial_pose"] == "truth" and told.summary["initial_poses"] == 1
    with pytest.raises(ReplayError, match="needs --map-bag"):
        replay(day2, tight, progress=False, initial_pose="truth")
    with pytest.raises(ReplayError, match="six numbers"):
        replay(day2, tight, progress=False, initial_pose="1,2")
    with pytest.raises(ReplayError, match="mode: localization"):
        replay(day1, cfg, progress=False, initial_pose="0,0,0,0,0,0")
