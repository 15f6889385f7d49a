"""``mptf slam`` end to end on short synthetic drives, the per-point times of simulated raw
sweeps, and pose-graph chains for further sessions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mptf_ros.cli.main import app
from conftest import ate_rmse

from mptf_ros.mapping.pose_graph import PoseGraph
from mptf_ros.world import Town, simulate_drive, write_rosbag

pytestmark = pytest.mark.timeout(300)

#: Scan Context, a little more permissive than its default (0.2): GICP verification and the
#: robust kernel handle what it lets through, and a short drive gets a few loops.
SCAN_CONTEXT = "descriptor: scan_context\ndistance_threshold: 0.3\n"


@pytest.fixture(scope="module")
def town() -> Town:
    return Town.generate(7)


def _read_clouds(bag: Path) -> list:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/points"]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]


def test_raw_sweeps_carry_their_firing_time_and_compensated_ones_zero(town: Town, tmp_path: Path) -> None:
    from mptf_ros.mapping.odometry import point_times

    raw = simulate_drive(town, "nuscenes", frames=2, traffic=False, motion_distortion=True)
    msg = _read_clouds(write_rosbag(tmp_path / "raw", raw, "nuscenes"))[1]
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "ring", "time"] and msg.point_step == 24
    np.testing.assert_array_equal(point_times(msg), raw[1].time)
    assert 0.045 < raw[1].time.max() < 0.05  # one 20 Hz sweep
    kitti = simulate_drive(town, "kitti", frames=1, traffic=False, motion_distortion=True)
    np.testing.assert_array_equal(point_times(_read_clouds(write_rosbag(tmp_path / "k", kitti, "kitti"))[0]), kitti[0].time)
    # Compensated sweeps: every point is exact at the stamp; the Velodyne layout keeps its time field, at 0.
    exact = simulate_drive(town, "kitti", frames=1, traffic=False)
    msg = _read_clouds(write_rosbag(tmp_path / "exact", exact, "kitti"))[0]
    assert msg.point_step == 22 and not point_times(msg).any()
    nus = _read_clouds(write_rosbag(tmp_path / "n", simulate_drive(town, "nuscenes", frames=1, traffic=False), "nuscenes"))[0]
    assert nus.point_step == 20 and point_times(nus) is None


def _slam(args: list[str], tmp_path: Path) -> dict:
    config = tmp_path / "scan_context.yaml"
    config.write_text(SCAN_CONTEXT)
    out = tmp_path / "slam_out"
    result = CliRunner().invoke(app, ["slam", *args, "--out", str(out), "--config", str(config), "--no-progress"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    print(result.output)
    return json.loads((out / "summary.json").read_text())


def test_mptf_slam_closes_loops_of_a_drifting_drive(town: Town, tmp_path: Path) -> None:
    # 150 keyframe-spaced scans (every 10th, 3.5 m apart, 75 s) with a 0.3 deg/s yaw-rate bias on /odom
    frames = simulate_drive(town, "nuscenes", frames=150, stride=10, odom_drift=(0.3, 0.01))
    bag = write_rosbag(tmp_path / "bag", frames, "nuscenes")
    summary = _slam([str(bag), "--odom-topic", "/odom"], tmp_path)
    out = tmp_path / "slam_out"
    for name in ("odometry.tum", "optimized.tum", "odometry.kitti", "optimized.kitti", "ground_truth.tum", "loops.csv",
                 "map.ply", "trajectory.png", "config.yaml"):
        assert (out / name).stat().st_size > 0, name
    stamps = [f.stamp_s for f in frames]
    for name in ("odometry", "optimized"):
        tum = np.loadtxt(out / f"{name}.tum")
        assert tum.shape == (len(frames), 8)
        np.testing.assert_allclose(tum[:, 0], stamps, atol=1e-6)  # the clouds' stamps
        np.testing.assert_allclose(np.linalg.norm(tum[:, 4:], axis=1), 1.0, atol=1e-6)
        kitti = np.loadtxt(out / f"{name}.kitti")
        assert kitti.shape == (len(frames), 12)
        np.testing.assert_allclose(kitti[:, [3, 7, 11]], tum[:, 1:4], atol=1e-5)
    odometry = np.loadtxt(out / "odometry.tum")
    np.testing.assert_allclose(odometry[:, 1:4], [f.odom_pose[:3, 3] for f in frames], atol=1e-5)
    # map.ply: a binary PLY whose header says how many float32 points follow
    data = (out / "map.ply").read_bytes()
    header, body = data.split(b"end_header\n", 1)
    count = int(next(line for line in header.decode().splitlines() if line.startswith("element vertex")).split()[-1])
    assert count == summary["map_points"] > 10_000 and len(body) == 12 * count
    loops = summary["loops"]
    assert loops["kept_by_robust_kernel"] >= 2 and loops["false_kept"] == 0
    rows = np.genfromtxt(out / "loops.csv", delimiter=",", names=True)
    assert len(np.atleast_1d(rows)) == loops["verified_candidates_used"]
    assert (np.atleast_1d(rows)["gt_distance_m"][np.atleast_1d(rows)["kept"] == 1] <= 9.0).all()
    ev = summary["evaluation"]
    print(f"APE odometry {ev['odometry']['ape_rmse_m']:.2f} m -> optimised {ev['optimized']['ape_rmse_m']:.2f} m")
    assert ev["optimized"]["ape_rmse_m"] * 2.0 < ev["odometry"]["ape_rmse_m"]
    assert "rpe_rmse_m_per_10m" in ev["optimized"]
    # the TUM files are evo's: the same APE from the files
    from evo.tools import file_interface

    from mptf_ros.evaluation.trajectory_error import trajectory_metrics

    ref = file_interface.read_tum_trajectory_file(str(out / "ground_truth.tum"))
    est = file_interface.read_tum_trajectory_file(str(out / "optimized.tum"))
    again = trajectory_metrics(est.poses_se3, ref.poses_se3)["ape_rmse_m"]
    assert again == pytest.approx(ev["optimized"]["ape_rmse_m"], rel=1e-4)


def test_mptf_slam_maps_two_sessions_into_one_graph(town: Town, tmp_path: Path) -> None:
    bags = []
    truth = []
    for k in range(2):
        frames = simulate_drive(town, "nuscenes", frames=80, stride=10, session=k, odom_drift=(0.3, 0.01))
        bags.append(str(write_rosbag(tmp_path / f"session_{k}", frames, "nuscenes")))
        truth.append(frames)
    summary = _slam([*bags, "--odom-topic", "/odom"], tmp_path)
    sessions = summary["sessions"]
    assert [s["placed"] for s in sessions] == [True, True], sessions
    assert sessions[1]["placement"]["agreeing"] >= 3
    ev = summary["evaluation"]
    joint = ev["optimized_all_sessions"]["ape_rmse_m"]
    print(f"two sessions: odometry APE {[e['odometry']['ape_rmse_m'] for e in ev['sessions']]}, optimised (one alignment) {joint:.2f} m")
    assert joint * 2.0 < ev["odometry_rms_of_sessions_ape_rmse_m"]
    assert summary["loops"]["false_kept"] == 0
    # both sessions in one frame: session 1's optimised poses are where session 0's are
    tum = np.loadtxt(tmp_path / "slam_out" / "optimized.tum")
    assert len(tum) == sum(len(f) for f in truth)


def test_mptf_slam_runs_kiss_icp_on_raw_sweeps_without_odometry(town: Town, tmp_path: Path) -> None:
    frames = simulate_drive(town, "nuscenes", frames=30, motion_distortion=True)
    bag = write_rosbag(tmp_path / "raw", frames, "nuscenes")
    summary = _slam([str(bag), "--threads", "1"], tmp_path)
    session = summary["sessions"][0]
    assert session["odometry"] == "kiss-icp" and session["deskewed"] == session["clouds"] == 30
    tum = np.loadtxt(tmp_path / "slam_out" / "odometry.tum")
    odometry = {i: np.eye(4) for i in range(len(tum))}
    for i, row in enumerate(tum):
        odometry[i][:3, 3] = row[1:4]
    truth = {i: f.pose for i, f in enumerate(frames)}
    travelled = np.linalg.norm(frames[-1].pose[:3, 3] - frames[0].pose[:3, 3])
    assert travelled > 10.0 and ate_rmse(odometry, truth, align=True) < 0.1
    # every scan of the drive: KISS-ICP can be trusted, and nothing says otherwise
    assert session["odometry_check"]["trusted"] and summary["odometry_warnings"] == []
    assert session["odometry_check"]["kiss_icp_threshold_m"]["max"] <= 2.0


def test_a_bag_without_clouds_fails_with_one_line(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["slam", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "not found" in result.output


def test_a_second_odometry_chain_is_placed_by_its_loops() -> None:
    """Two drives of one square in their own odometry frames: the second chain starts 2 m and
    3 degrees off, loops tie it to the first, and the optimiser moves it onto the truth."""

    def square(offset: float) -> list[np.ndarray]:
        poses = []
        for i in range(40):
            side, along = divmod(i, 10)
            T = np.eye(4)
            c, s = np.cos(side * np.pi / 2), np.sin(side * np.pi / 2)
            T[:2, :2] = [[c, -s], [s, c]]
            corner = [np.array([0, 0]), np.array([20, 0]), np.array([20, 20]), np.array([0, 20])][side]
            T[:2, 3] = corner + 2.0 * along * np.array([c, s]) + offset
            poses.append(T)
        return poses

    truth = square(0.0) + square(0.3)
    second_frame = np.eye(4)  # session 1's odometry frame in the map
    second_frame[:2, 3] = [5.0, -3.0]
    graph = PoseGraph(robust="cauchy")
    for k in range(40):
        graph.add_odometry(k, truth[k])
    start = truth[40].copy()
    a = np.radians(3.0)
    start[:3, :3] = start[:3, :3] @ [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    start[:2, 3] += [1.5, 1.3]
    for k in range(40, 80):
        graph.add_odometry(k, np.linalg.inv(second_frame) @ truth[k], new_chain_at=start if k == 40 else None)
    for k in range(40, 80, 4):
        graph.add_loop(k, k - 40, np.linalg.inv(truth[k - 40]) @ truth[k])
    with pytest.raises(ValueError, match="cannot start a new chain"):
        PoseGraph().add_odometry(0, np.eye(4), new_chain_at=np.eye(4))
    graph.optimize()
    est = graph.poses()
    assert ate_rmse(est, dict(enumerate(truth))) < 0.05


def test_keyframe_edges_register_nearby_keyframes_and_drop_what_the_odometry_cannot_explain(town: Town) -> None:
    from mptf_ros.mapping.slam import KeyframeEdges

    frames = simulate_drive(town, "nuscenes", frames=7, stride=3, traffic=False)  # about 1.4 m apart
    edges = KeyframeEdges(gaps=(1, 3), voxel=0.4)
    tilt = np.eye(4)  # the odometry's error: 0.5 degree of pitch, 0.1 m of height per keyframe
    tilt[:3, :3] = [[np.cos(0.0087), 0, np.sin(0.0087)], [0, 1, 0], [-np.sin(0.0087), 0, np.cos(0.0087)]]
    tilt[2, 3] = 0.1
    odom = frames[0].pose
    found = []
    for k, f in enumerate(frames):
        if k:
            odom = odom @ np.linalg.inv(frames[k - 1].pose) @ f.pose @ tilt
        found += edges.add(k, odom, f.xyz[np.linalg.norm(f.xyz, axis=1) > 1.0])
    assert sorted((e.key_from, e.key_to) for e in found) == sorted([(k - 1, k) for k in range(1, 7)] + [(k - 3, k) for k in range(3, 7)])
    for e in found:
        G = np.linalg.inv(frames[e.key_from].pose) @ frames[e.key_to].pose
        E = np.linalg.inv(G) @ e.T
        assert np.linalg.norm(E[:3, 3]) < 0.05 and np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))) < 0.2
    wild = odom.copy()
    wild[:3, 3] += [3.0, 0.0, 0.0]  # a guess 3 m off: GICP lands far from it, the edge is dropped
    assert edges.add(7, wild, frames[-1].xyz) == [] and edges.rejected >= 1


@pytest.fixture(scope="module")
def short_bag(town: Town, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three scans with /odom: a complete run takes seconds."""
    return write_rosbag(tmp_path_factory.mktemp("short") / "bag", simulate_drive(town, "nuscenes", frames=3), "nuscenes")


def _out_cases(tmp_path: Path) -> list[tuple[Path, str]]:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    cases = [(blocker, "is an existing file, not a folder"),
             (blocker / "slam_out", f"cannot be created: {blocker} is a file")]
    sysfs = Path("/sys")  # a folder nobody may create files in, root included
    if sysfs.is_dir() and _probe_fails(sysfs):
        cases += [(sysfs, "is not writable"), (sysfs / "slam_out", "cannot be created: /sys is not writable")]
    return cases


def _probe_fails(folder: Path) -> bool:
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder):
            return False
    except OSError:
        return True


def test_mptf_slam_refuses_an_output_folder_it_cannot_write_before_the_run(short_bag: Path, tmp_path: Path) -> None:
    """It used to map the whole bag and then stop on a traceback while writing."""
    for out, message in _out_cases(tmp_path):
        result = CliRunner().invoke(app, ["slam", str(short_bag), "--odom-topic", "/odom", "--descriptor", "scan_context",
                                          "--out", str(out), "--no-progress"])
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert result.exit_code == 2 and len(lines) == 1, result.output
        assert lines[0].startswith(f"error: --out {out} {message}") and "Traceback" not in result.output, lines
        assert not (tmp_path / "a_file" / "slam_out").exists()
    # --verbose: the same error with its traceback
    result = CliRunner().invoke(app, ["slam", str(short_bag), "--out", str(tmp_path / "a_file"), "--verbose"])
    assert result.exit_code != 0 and "is an existing file" in str(result.exception)


def test_mptf_slam_refuses_a_read_only_output_folder(short_bag: Path, tmp_path: Path) -> None:
    """A read-only file system (a tmpfs mounted read-only in a user and mount namespace)."""
    import shutil
    import subprocess
    import sys

    unshare = shutil.which("unshare")
    folder = tmp_path / "read_only"
    folder.mkdir()
    mptf = Path(sys.executable).parent / "mptf"
    script = (f"mount -t tmpfs -o ro none {folder} || exit 99; "
              f"exec {mptf} slam {short_bag} --odom-topic /odom --no-progress --out {folder / 'slam_out'}")
    if unshare is None:
        pytest.skip("no unshare")
    proc = subprocess.run([unshare, "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=120)
    if proc.returncode == 99:
        pytest.skip(f"cannot mount a read-only tmpfs here: {proc.stderr.strip()}")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.strip() == (f"error: --out {folder / 'slam_out'} cannot be created: {folder} is not writable "
                                   "(Read-only file system)"), proc.stderr


def test_mptf_slam_warns_when_the_clouds_are_too_far_apart_for_kiss_icp(town: Town, tmp_path: Path) -> None:
    """Every 10th scan of the 20 Hz drive (3.5 m and up to 14 degrees between clouds): KISS-ICP
    used to drift by tens of metres without a word. The run goes on; the log and summary.json
    say it (the check itself: docs/slam.md; the normal drive stays quiet, above)."""
    frames = simulate_drive(town, "nuscenes", frames=18, stride=10, traffic=False)
    bag = write_rosbag(tmp_path / "sparse", frames, "nuscenes")
    config = tmp_path / "scan_context.yaml"
    config.write_text(SCAN_CONTEXT)
    out = tmp_path / "slam_out"
    result = CliRunner().invoke(app, ["slam", str(bag), "--out", str(out), "--config", str(config), "--no-progress",
                                      "--threads", "1", "--keyframe-edges", "none"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    summary = json.loads((out / "summary.json").read_text())
    check = summary["sessions"][0]["odometry_check"]
    print(check, summary["odometry_warnings"])
    assert not check["trusted"] and check["kiss_icp_threshold_m"]["max"] > 3.0 and check["clouds_over_limit"] >= 1
    assert len(summary["odometry_warnings"]) == 1 and "KISS-ICP odometry cannot be trusted" in summary["odometry_warnings"][0]
    assert f"warning: {summary['odometry_warnings'][0]}" in result.output
    assert (out / "optimized.tum").exists()
