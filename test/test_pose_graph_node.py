"""The ``pose_graph`` node with real rclpy in a loopback-only namespace.

The node runs as its own process (``.venv/bin/pose_graph``); this test publishes a drifting
odometry stream and loop candidates (true ones and wrong ones), and checks the optimised
``nav_msgs/Path``, the loop markers, the map-to-odom correction and the corrected odometry
against the optimised graph, the map (topic and service) and the trajectory file written on
shutdown.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_pose_graph import _candidate, _drive

from mptf_ros.loop_candidates import encode
from conftest import ate_rmse
from mptf_ros.poses import pose_from_xyzquat, quat_from_matrix, rotation_angle

pytestmark = pytest.mark.timeout(240)

BIN = Path(sys.executable).parent


def spin_until(node: object, condition: Callable[[], bool], timeout: float, what: str) -> None:
    import rclpy

    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        rclpy.spin_once(node, timeout_sec=0.05)


def start(cmd: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(cmd, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen, log: Path) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise AssertionError(f"{proc.args[0]} ignored SIGINT:\n{log.read_text()}") from None
    return proc.returncode


def odometry_msg(stamp: float, T: np.ndarray) -> object:
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
    msg.header.stamp.sec = int(stamp)
    msg.header.stamp.nanosec = int(round((stamp - int(stamp)) * 1e9))
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z = (float(v) for v in T[:3, 3])
    q.x, q.y, q.z, q.w = quat_from_matrix(T[:3, :3])
    return msg


def test_pose_graph_node_optimises_a_drifting_drive(ros_env: dict[str, str], tmp_path: Path) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TransformStamped
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import MarkerArray

    from mptf_ros.sensors.pointcloud import cloud_from_msg

    drive = _drive(laps=2, step=1.0, every=10, outlier_rate=0.2)
    stamps = 0.1 * np.arange(len(drive.truth))
    by_query: dict[int, list] = {}
    for q, m, T in drive.loops:
        by_query.setdefault(q, []).insert(0, _candidate(drive, q, m, T, stamps))  # a wrong one goes first
    trajectory = tmp_path / "optimised.tum"
    map_file = tmp_path / "map.ply"
    log = tmp_path / "pose_graph.log"
    node_proc = start(
        # keyframe_distance as an integer (a double parameter takes one), a misspelt parameter (named
        # once); max_loops_per_second: the drive goes in at ten times its own rate, its loops too
        [str(BIN / "pose_graph"), "--ros-args", "-p", "keyframe_distance:=2", "-p", "max_loops_per_query:=2",
         "-p", "publish_every_n_keyframes:=100000", "-p", f"trajectory_path:={trajectory}", "-p", f"map_path:={map_file}",
         "-p", "min_fitnes:=0.9", "-p", "max_loops_per_second:=50.0", "-p", "diagnostics_period_s:=0.2"],
        ros_env, log,
    )
    rclpy.init()
    node = rclpy.create_node("pose_graph_feeder")
    try:
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        odom_pub = node.create_publisher(Odometry, "/odom", reliable)
        cand_pub = node.create_publisher(Float64MultiArray, "/mptf/loop_candidates", reliable)
        paths: list = []
        markers: list = []
        node.create_subscription(PathMsg, "/mptf/optimized_path", paths.append, latched)
        node.create_subscription(MarkerArray, "/mptf/pose_graph_markers", markers.append, latched)
        diagnostics: list = []
        node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, reliable)
        corrections: dict[float, object] = {}
        corrected: dict[float, object] = {}
        maps: list = []

        def by_stamp(store: dict) -> Callable[[object], None]:
            return lambda msg: store.__setitem__(round(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, 3), msg)

        node.create_subscription(TransformStamped, "/mptf/map_to_odom", by_stamp(corrections), reliable)
        node.create_subscription(Odometry, "/mptf/odometry", by_stamp(corrected), reliable)
        node.create_subscription(PointCloud2, "/mptf/map", maps.append, latched)
        save_map = node.create_client(Trigger, "/pose_graph/save_map")
        spin_until(
            node, lambda: odom_pub.get_subscription_count() > 0 and cand_pub.get_subscription_count() > 0
            and save_map.service_is_ready(),
            60, f"the pose_graph node to subscribe (log: {log.read_text() if log.exists() else ''})",
        )
        last_query = max(by_query)
        start_time = time.monotonic()
        for i, (stamp, T) in enumerate(zip(stamps, drive.odometry)):
            odom_pub.publish(odometry_msg(float(stamp), T))
            if i in by_query:
                cand_pub.publish(encode(by_query[i], Float64MultiArray(), MultiArrayDimension))
            # 100 Hz odometry (ten times the drive's own rate): the node keeps up on two busy cores.
            while time.monotonic() < start_time + (i + 1) / 100.0:
                rclpy.spin_once(node, timeout_sec=0.002)
        spin_until(
            node,
            lambda: bool(paths) and paths[-1].poses[-1].header.stamp.sec + 1e-9 * paths[-1].poses[-1].header.stamp.nanosec
            >= stamps[last_query] - 1.0,
            60, f"the path after the last loop ({len(paths)} paths, last {paths[-1].poses[-1].header.stamp.sec if paths else None}, want {stamps[last_query]:.1f}); log: {log.read_text()}",
        )
        path = paths[-1]
        assert path.header.frame_id == "map"  # the optimised frame: map_frame
        keyframe_stamps = [p.header.stamp.sec + 1e-9 * p.header.stamp.nanosec for p in path.poses]
        index = [int(round(t / 0.1)) for t in keyframe_stamps]
        optimised = {
            k: pose_from_xyzquat(p.pose.position.x, p.pose.position.y, p.pose.position.z,
                                 p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w)
            for k, p in enumerate(path.poses)
        }
        truth = {k: drive.truth[i] for k, i in enumerate(index)}
        odometry = {k: drive.odometry[i] for k, i in enumerate(index)}
        # Aligned ATE: the first odometry messages may go before discovery completes, so the
        # graph's fixed first pose is a drifted one; evo's `-a` alignment takes that out.
        ate_odometry, ate = ate_rmse(odometry, truth, align=True), ate_rmse(optimised, truth, align=True)
        print(f"published candidates: {len(path.poses)} keyframes, aligned ATE odometry {ate_odometry:.2f} m -> {ate:.2f} m")
        assert ate * 5.0 <= ate_odometry, (ate, ate_odometry)
        # Markers: one line per loop; the wrong candidates are those the consistency gate kept out
        # (/diagnostics: inconsistent) and those the graph overruled (red).
        # Settled: the newest diagnostics have counted every candidate sent and the newest
        # markers draw every loop they count (under load either may lag the path).
        total = sum(len(v) for v in by_query.values())

        def settled() -> bool:
            if not markers or not diagnostics:
                return False
            now = {kv.key: int(float(kv.value)) for kv in diagnostics[-1].status[0].values}
            return now["candidates"] == total and len(markers[-1].markers[0].colors) // 2 == now["loops"]

        spin_until(node, settled, 20, "loop markers and diagnostics of every candidate")
        lines = markers[-1].markers[0]
        colors = [(round(c.r), round(c.g)) for c in lines.colors[::2]]
        assert len(lines.points) == 2 * len(colors) and len(colors) > 10
        counts = {kv.key: int(float(kv.value)) for kv in diagnostics[-1].status[0].values}
        assert counts["rate_limited"] == 0
        assert colors.count((1, 0)) + counts["inconsistent"] == drive.wrong, (colors.count((1, 0)), counts, drive.wrong)
        # The map: the latched keyframe centres of the newest path (the node may still be
        # publishing: compare the newest of both), and the same on request.
        spin_until(node, lambda: bool(maps) and maps[-1].width == len(paths[-1].poses), 30, "the map cloud")
        centres = cloud_from_msg(maps[-1], intensity_field=None).xyz
        newest_path = [[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in paths[-1].poses]
        np.testing.assert_allclose(centres, newest_path, atol=1e-3)
        future = save_map.call_async(Trigger.Request())
        spin_until(node, future.done, 30, "the save_map service")
        assert future.result().success, future.result().message
        saved = int(future.result().message.split()[0])
        # One more odometry message after the last optimisation: its correction is that of the
        # newest keyframe in the optimised graph (written on shutdown, below).
        extra_stamp = float(stamps[-1]) + 0.1
        odom_pub.publish(odometry_msg(extra_stamp, drive.odometry[-1]))
        key = round(extra_stamp, 3)
        spin_until(node, lambda: key in corrections and key in corrected, 30, "the correction of the last odometry message")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        rc = stop(node_proc, log)
    assert rc == 0, log.read_text()
    tum = np.loadtxt(trajectory)
    assert tum.ndim == 2 and tum.shape[1] == 8 and len(tum) >= len(path.poses)
    assert "loops of" in log.read_text()
    assert log.read_text().count("ignoring unknown parameters min_fitnes (not parameters of pose_graph") == 1
    ply_header = map_file.read_bytes().split(b"end_header", 1)[0].decode()
    assert f"element vertex {saved}" in ply_header and len(path.poses) <= saved <= len(tum)
    # /mptf/map_to_odom against the optimised graph: newest keyframe's pose times the inverse
    # of its odometry pose; /mptf/odometry is that correction applied to the message's pose.
    def pose_of(t: object) -> np.ndarray:
        tr, q = t.transform.translation, t.transform.rotation
        return pose_from_xyzquat(tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w)

    last = tum[-1]
    newest = pose_from_xyzquat(*last[1:8])
    expected = newest @ np.linalg.inv(drive.odometry[int(round(last[0] / 0.1))])
    M = pose_of(corrections[key])
    assert corrections[key].header.frame_id == "map" and corrections[key].child_frame_id == "odom"
    np.testing.assert_allclose(M[:3, 3], expected[:3, 3], atol=0.05)
    np.testing.assert_allclose(M[:3, :3], expected[:3, :3], atol=5e-3)
    c = corrected[key].pose.pose
    C = pose_from_xyzquat(c.position.x, c.position.y, c.position.z,
                          c.orientation.x, c.orientation.y, c.orientation.z, c.orientation.w)
    assert corrected[key].header.frame_id == "map" and corrected[key].child_frame_id == "base_link"
    np.testing.assert_allclose(C, M @ drive.odometry[-1], atol=1e-5)
    # every odometry message got its correction, and the corrections moved the drift away
    assert len(corrected) >= 0.9 * len(stamps) and len(corrections) == len(corrected)
    assert not np.allclose(M, np.eye(4), atol=0.5)


def test_pose_graph_node_fed_by_a_running_place_recognizer(ros_env: dict[str, str], tmp_path: Path) -> None:
    """place_recognizer (Scan Context + GICP) -> /mptf/loop_candidates -> pose_graph -> Path."""
    import rclpy
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float64MultiArray
    from test_recognizer import drive_clouds
    from visualization_msgs.msg import MarkerArray

    from mptf_ros.loop_candidates import decode
    from mptf_ros.ros.conversions import cloud_to_msg

    clouds, truth = drive_clouds(laps=2, side=30.0)
    # Odometry of the LiDAR with a yaw-rate bias: 0.006 rad per 2 m step.
    odometry = [truth[0].copy()]
    for a, b in zip(truth[:-1], truth[1:]):
        bias = np.eye(4)
        bias[:2, :2] = [[np.cos(0.006), -np.sin(0.006)], [np.sin(0.006), np.cos(0.006)]]
        odometry.append(odometry[-1] @ np.linalg.inv(a) @ b @ bias)
    stamps = [c.stamp_s for c in clouds]

    recognizer_log, graph_log = tmp_path / "place_recognizer.log", tmp_path / "pose_graph.log"
    recognizer = start(
        [str(BIN / "place_recognizer"), "--ros-args", "-p", "descriptor:=scan_context", "-p", "exclude_recent_s:=20.0",
         "-p", "exclude_recent_frames:=10"],
        ros_env, recognizer_log,
    )
    graph = start([str(BIN / "pose_graph"), "--ros-args", "-p", "keyframe_distance:=1.0"], ros_env, graph_log)
    rclpy.init()
    node = rclpy.create_node("pose_graph_recognizer_feeder")
    try:
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        cloud_pub = node.create_publisher(PointCloud2, "/points", qos_profile_sensor_data)
        odom_pub = node.create_publisher(Odometry, "/odom", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        candidates: list = []
        paths: list = []
        markers: list = []
        node.create_subscription(Float64MultiArray, "/mptf/loop_candidates", candidates.append,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        node.create_subscription(PathMsg, "/mptf/optimized_path", paths.append, latched)
        node.create_subscription(MarkerArray, "/mptf/pose_graph_markers", markers.append, latched)
        spin_until(
            node,
            lambda: cloud_pub.get_subscription_count() > 0 and odom_pub.get_subscription_count() > 0
            and node.count_publishers("/mptf/loop_candidates") > 0 and node.count_subscribers("/mptf/loop_candidates") > 1,
            90, "both nodes' endpoints",
        )
        for cloud, pose in zip(clouds, odometry):
            odom_pub.publish(odometry_msg(cloud.stamp_s, pose))
            cloud_pub.publish(cloud_to_msg(cloud.xyz, cloud.intensity, cloud.stamp_ns))
            end = time.monotonic() + 0.15  # the recognizer keeps only the newest cloud: pace them
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.02)
        # Done when no candidate came for 3 s (the pose_graph node re-optimises well within that).
        quiet = {"n": -1, "since": time.monotonic()}

        def settled() -> bool:
            if len(candidates) != quiet["n"]:
                quiet["n"], quiet["since"] = len(candidates), time.monotonic()
            return bool(candidates) and bool(paths) and time.monotonic() - quiet["since"] > 3.0

        spin_until(node, settled, 90, "the recognizer's last candidates")
        found = [c for msg in candidates for c in decode(msg)]
        assert len(found) >= 10, f"only {len(found)} candidates from place_recognizer"
        lines = markers[-1].markers[0]
        assert len(lines.points) >= 2 * 10  # loops in the graph
        path = paths[-1]
        index = {round(s, 3): i for i, s in enumerate(stamps)}
        frames = [index[round(p.header.stamp.sec + 1e-9 * p.header.stamp.nanosec, 3)] for p in path.poses]
        optimised = {
            k: pose_from_xyzquat(p.pose.position.x, p.pose.position.y, p.pose.position.z,
                                 p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w)
            for k, p in enumerate(path.poses)
        }
        ref = {k: truth[i] for k, i in enumerate(frames)}
        ate_odometry = ate_rmse({k: odometry[i] for k, i in enumerate(frames)}, ref, align=True)
        ate = ate_rmse(optimised, ref, align=True)
        print(f"recognizer-fed: {len(found)} candidates, {len(lines.points) // 2} loops, {len(path.poses)} keyframes, "
              f"aligned ATE odometry {ate_odometry:.2f} m -> optimised {ate:.2f} m")
        assert ate * 3.0 <= ate_odometry, (ate, ate_odometry)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        rc_graph = stop(graph, graph_log)
        rc_recognizer = stop(recognizer, recognizer_log)
    assert rc_graph == 0, graph_log.read_text()
    assert rc_recognizer == 0, recognizer_log.read_text()


@pytest.mark.parametrize("param,message", [
    ("robust_kernel:=gnc", "robust_kernel gnc is a batch method"),
    ("odometry_sigmas:=[0.1]", "odometry_sigmas must be 2 positive finite numbers"),
    ("min_fitness:=1.5", "min_fitness must lie in [0, 1], got 1.5"),
    ("odom_topic:='bad topic'", "odom_topic 'bad topic' is not a valid ROS topic name"),
    ("publish_tf:=maybe", "expecting type 'BOOL'"),  # refused by rclpy itself: the same one line
])
def test_a_bad_parameter_stops_the_node_with_one_line(ros_env: dict[str, str], tmp_path: Path, param: str,
                                                      message: str) -> None:
    log = tmp_path / "pose_graph.log"
    proc = start([str(BIN / "pose_graph"), "--ros-args", "-p", param], ros_env, log)
    assert proc.wait(timeout=60) == 1, log.read_text()
    lines = [line for line in log.read_text().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("pose_graph: ") and message in lines[0], log.read_text()


def _garbage_candidates(rng: np.random.Generator, n: int, t_max: float) -> list:
    """``n`` candidates no pose graph should believe: random stamps (some NaN, inf, 1e18),
    random poses (unit, zero and non-unit quaternions, translations from 1 m to 1e308, NaN,
    inf), random fitness (some NaN, negative, 5). A fixed seed: the same flood every run."""
    from mptf_ros.loop_candidates import LoopCandidate

    out = []
    for _ in range(n):
        scale = rng.choice([1.0, 5.0, 10.0, 20.0, 1e3, 1e308])
        xyz = scale * rng.uniform(-1.0, 1.0, 3)
        if rng.random() < 0.1:
            xyz[rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
        q = rng.normal(size=4)
        r = rng.random()
        q = np.zeros(4) if r < 0.1 else q * rng.uniform(0.0, 5.0) if r < 0.2 else q / np.linalg.norm(q)
        stamps = rng.uniform(-10.0, t_max + 10.0, 2)
        if rng.random() < 0.05:
            stamps[rng.integers(2)] = rng.choice([np.nan, np.inf, 1e18, -1e18])
        fitness = rng.random() if rng.random() < 0.8 else rng.choice([np.nan, 5.0, -1.0, np.inf])
        out.append(LoopCandidate(stamps[0], stamps[1], float(rng.integers(10**6)), float(rng.integers(10**6)),
                                 rng.random(), rng.normal(), *xyz, *q, fitness))
    return out


def test_pose_graph_node_survives_a_1e308_candidate_and_a_flood_and_writes_its_trajectory_on_sigterm(
        ros_env: dict[str, str], tmp_path: Path) -> None:
    """The rows of issue 22: one candidate with x = 1e308 (fitness 1) stopped the node with a
    PoseGraphError and no trajectory; 10,000 garbage candidates moved map_to_odom by metres."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import TransformStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    drive = _drive(laps=2, step=2.0, every=10)
    stamps = 0.1 * np.arange(len(drive.truth))
    held_back = drive.loops[-1]  # a true loop kept for after the flood
    by_query = {q: _candidate(drive, q, m, T, stamps) for q, m, T in drive.loops[:-1]}
    trajectory = tmp_path / "optimised.tum"
    log = tmp_path / "pose_graph.log"
    node_proc = start(
        [str(BIN / "pose_graph"), "--ros-args", "-p", "keyframe_distance:=2.0", "-p", f"trajectory_path:={trajectory}",
         "-p", "publish_every_n_keyframes:=100000", "-p", "diagnostics_period_s:=0.1", "-p", "log_throttle_s:=1.0"],
        ros_env, log,
    )
    rclpy.init()
    node = rclpy.create_node("pose_graph_garbage_feeder")
    diagnostics: list = []
    corrections: dict[float, object] = {}

    def counters() -> dict[str, float]:
        if not diagnostics:
            return {}
        return {kv.key: float(kv.value) for kv in diagnostics[-1].status[0].values}

    def correction_at(stamp: float) -> np.ndarray:
        odom_pub.publish(odometry_msg(stamp, drive.odometry[-1]))
        key = round(stamp, 3)
        spin_until(node, lambda: key in corrections, 30, f"the correction of odometry at {stamp:.1f} s; log: {log.read_text()}")
        t, q = corrections[key].transform.translation, corrections[key].transform.rotation
        return pose_from_xyzquat(t.x, t.y, t.z, q.x, q.y, q.z, q.w)

    try:
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        odom_pub = node.create_publisher(Odometry, "/odom", reliable)
        cand_pub = node.create_publisher(Float64MultiArray, "/mptf/loop_candidates", reliable)
        node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, reliable)
        node.create_subscription(TransformStamped, "/mptf/map_to_odom", lambda m: corrections.__setitem__(
            round(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec, 3), m), reliable)
        spin_until(node, lambda: odom_pub.get_subscription_count() > 0 and cand_pub.get_subscription_count() > 0
                   and bool(diagnostics), 60, f"the pose_graph node (log: {log.read_text() if log.exists() else ''})")

        def send(cands: list) -> None:
            cand_pub.publish(encode(cands, Float64MultiArray(), MultiArrayDimension))

        began = time.monotonic()
        for i, (stamp, T) in enumerate(zip(stamps, drive.odometry)):
            odom_pub.publish(odometry_msg(float(stamp), T))
            if i in by_query:
                send([by_query[i]])
            while time.monotonic() < began + (i + 1) / 50.0:  # 5 loops a second: under max_loops_per_second
                rclpy.spin_once(node, timeout_sec=0.002)
        # Best-effort odometry may lose a message on busy cores: more odometry until no candidate waits.
        flush = [float(stamps[-1])]

        def settled() -> bool:
            c = counters()
            if c.get("candidates", 0) == len(by_query) and c.get("waiting", 1) == 0:
                return True
            flush[0] += 0.01
            odom_pub.publish(odometry_msg(flush[0], drive.odometry[-1]))
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.02)
            return False

        spin_until(node, settled, 60, f"the true loops ({counters()}); log: {log.read_text()}")
        true_loops = counters()["loops"]
        assert true_loops >= 0.9 * len(by_query), counters()
        # One candidate 1e308 m away with fitness 1 on a true pair: skipped, the node stays up.
        q, m, T = held_back
        absurd = _candidate(drive, q, m, T, stamps, fitness=1.0)
        absurd.x = 1e308
        send([absurd])
        spin_until(node, lambda: counters().get("too_far", 0) == 1, 30, f"the 1e308 candidate counted ({counters()})")
        assert node_proc.poll() is None, log.read_text()
        before = correction_at(flush[0] + 0.1)
        # 10,000 garbage candidates, one a message, 100 at a time (the queue's depth: every one arrives).
        flood = _garbage_candidates(np.random.default_rng(22), 10_000, float(stamps[-1]))
        seen = counters()["candidates"]
        began = time.monotonic()
        for k in range(0, len(flood), 100):
            for c in flood[k:k + 100]:
                send([c])
            spin_until(node, lambda: counters().get("candidates", 0) >= seen + k + 100, 60,
                       f"the flood counted ({counters()})")
        print(f"10,000 garbage candidates in {time.monotonic() - began:.1f} s")
        assert node_proc.poll() is None, log.read_text()
        flooded = counters()
        after = correction_at(flush[0] + 0.2)
        # The true correction is the one the true loops gave (before the flood); where it puts the
        # robot against the ground truth is the graph's accuracy, the same before and after.
        moved = np.linalg.norm(after[:3, 3] - before[:3, 3])
        turned = np.degrees(rotation_angle(np.linalg.inv(before) @ after))
        off = np.linalg.norm((after @ drive.odometry[-1])[:3, 3] - drive.truth[-1][:3, 3])
        print(f"flood: {flooded}; map_to_odom moved {100 * moved:.2f} cm, {turned:.4f} deg (before "
              f"{before[:3, 3].round(3)}, after {after[:3, 3].round(3)}); corrected pose {100 * off:.1f} cm from the truth")
        assert moved < 0.03 and turned < 0.05, (before, after)
        assert flooded["candidates"] == seen + len(flood) and flooded["loops"] <= true_loops + 5
        skipped = sum(flooded[k] for k in ("non_finite", "bad_quaternion", "bad_fitness", "too_far", "low_fitness",
                                           "rate_limited", "no_odometry", "same_keyframe", "inconsistent"))
        assert skipped + flooded["loops"] - true_loops + flooded["waiting"] + flooded["expired"] >= len(flood)
        assert diagnostics[-1].status[0].level == DiagnosticStatus.WARN  # things were skipped just now
        # A true loop after the flood still gets in.
        time.sleep(0.2)  # the rate limit refills
        send([_candidate(drive, q, m, T, stamps, fitness=0.9)])
        spin_until(node, lambda: counters().get("loops", 0) == flooded["loops"] + 1, 30,
                   f"the good loop after the flood ({counters()})")
        closer = np.linalg.norm((correction_at(flush[0] + 0.3) @ drive.odometry[-1])[:3, 3] - drive.truth[-1][:3, 3])
        print(f"after the good loop: corrected pose {100 * closer:.1f} cm from the truth")
        assert closer < off
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        if node_proc.poll() is None:
            node_proc.send_signal(signal.SIGTERM)
        try:
            rc = node_proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            node_proc.kill()
            raise AssertionError(f"pose_graph ignored SIGTERM:\n{log.read_text()}") from None
    assert rc == 0, log.read_text()
    tum = np.loadtxt(trajectory)
    assert tum.ndim == 2 and tum.shape[1] == 8 and len(tum) == counters()["keyframes"], tum.shape
    assert np.isfinite(tum).all()
    text = log.read_text()
    assert "skipped:" in text and "too_far" in text and "Traceback" not in text, text


def test_an_error_in_a_callback_is_counted_and_the_trajectory_still_written(ros_env: dict[str, str],
                                                                          tmp_path: Path) -> None:
    """In one process: a callback that raises is counted (``failed``), the node goes on, and
    shutdown writes the trajectory; a trajectory that cannot be written is the one failure."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from mptf_ros.ros.pose_graph_node import PoseGraphNode

    drive = _drive(laps=1, step=2.0)
    stamps = 0.1 * np.arange(len(drive.truth))
    trajectory = tmp_path / "optimised.tum"
    rclpy.init()
    try:
        graph = PoseGraphNode(parameter_overrides=[Parameter("trajectory_path", value=str(trajectory)),
                                                   Parameter("keyframe_distance", value=1.0)])
        feeder = rclpy.create_node("pose_graph_error_feeder")
        executor = SingleThreadedExecutor()
        executor.add_node(graph)
        executor.add_node(feeder)
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        odom_pub = feeder.create_publisher(Odometry, "/odom", reliable)
        cand_pub = feeder.create_publisher(Float64MultiArray, "/mptf/loop_candidates", reliable)

        def spin_until_true(condition: Callable[[], bool], what: str) -> None:
            deadline = time.monotonic() + 30
            while not condition():
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                executor.spin_once(timeout_sec=0.02)

        spin_until_true(lambda: odom_pub.get_subscription_count() > 0 and cand_pub.get_subscription_count() > 0,
                        "discovery")

        def broken(candidates: object) -> int:
            raise RuntimeError("a bug in the core")

        graph.driver.add_candidates = broken
        cand_pub.publish(encode([_candidate(drive, 1, 0, np.eye(4), stamps)], Float64MultiArray(), MultiArrayDimension))
        spin_until_true(lambda: graph.node_counts["failed"] == 1, "the failing callback")
        for stamp, T in zip(stamps, drive.odometry):
            odom_pub.publish(odometry_msg(float(stamp), T))
        spin_until_true(lambda: graph.driver.counts["odometry"] == len(stamps), "the odometry after the error")
        assert graph.diagnostics_values()["failed"] == 1
        assert graph.shutdown()
        assert len(np.loadtxt(trajectory)) == graph.driver.counts["keyframes"] > 10
        graph.trajectory_path = str(trajectory / "cannot_be")  # under a file: the write fails
        assert not graph.shutdown()
        graph.destroy_node()
        feeder.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_a_trajectory_that_cannot_be_written_is_the_exit_status(ros_env: dict[str, str], tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    log = tmp_path / "pose_graph.log"
    proc = start([str(BIN / "pose_graph"), "--ros-args", "-p", f"trajectory_path:={blocker / 'optimised.tum'}"],
                 ros_env, log)
    deadline = time.monotonic() + 60
    while "pose_graph: odometry" not in (log.read_text() if log.exists() else ""):
        assert time.monotonic() < deadline and proc.poll() is None, log.read_text()
        time.sleep(0.1)
    assert stop(proc, log) == 1, log.read_text()
    assert "pose_graph: writing the trajectory to" in log.read_text() and "Traceback" not in log.read_text()
