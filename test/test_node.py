"""The installed ``place_recognizer`` executable with real rclpy, in a loopback-only namespace.

Run with ``make test`` (or ``unshare -rn sh -c 'ip link set lo up && ... pytest test/test_node.py'``).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_recognizer import drive_clouds  # noqa: E402  (the tiny box-world drive)

REPO = Path(__file__).resolve().parents[1]
EXE = Path(sys.executable).parent / "place_recognizer"

pytestmark = pytest.mark.timeout(240)


def wait_for(cond: Callable[[], bool], timeout: float, what: str, proc: subprocess.Popen | None = None,
             state: Callable[[], object] | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"node exited ({proc.returncode}) while waiting for {what}:\n{proc.stdout.read()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}" + (f": {state()}" if state else ""))
        time.sleep(0.02)


def start_node(env: dict[str, str], **params: object) -> subprocess.Popen:
    args = [str(EXE), "--ros-args"]
    for k, v in params.items():
        value = ("true" if v else "false") if isinstance(v, bool) else str(v)
        args += ["-p", f"{k}:={value}"]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)


def stop_node(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError(f"node did not stop on SIGINT:\n{out}") from None
    return out


class Peer:
    """The test's own rclpy node: publishes clouds and odometry, records every output."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Float64MultiArray
        from visualization_msgs.msg import MarkerArray

        from mptf_ros.ros.place_recognizer_node import OUTPUT_QOS

        rclpy.init()
        self.node = rclpy.create_node("node_test_peer")
        self.clouds = self.node.create_publisher(PointCloud2, "/points", qos_profile_sensor_data)
        self.odom = self.node.create_publisher(Odometry, "/odom", 100)
        self.got: dict[str, list] = {"cands": [], "lio": [], "markers": [], "diag": []}
        self.lock = threading.Lock()
        for key, typ, topic in (("cands", Float64MultiArray, "/mptf/loop_candidates"),
                                ("lio", Float64MultiArray, "lio_loop/loop_closure_detection"),
                                ("markers", MarkerArray, "/mptf/loop_markers"),
                                ("diag", DiagnosticArray, "/diagnostics")):
            self.node.create_subscription(typ, topic, lambda m, k=key: self._keep(k, m), OUTPUT_QOS)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _keep(self, key: str, msg: object) -> None:
        with self.lock:
            self.got[key].append(msg)

    def count(self, key: str) -> int:
        with self.lock:
            return len(self.got[key])

    def diag_value(self, key: str) -> int:
        with self.lock:
            if not self.got["diag"]:
                return -1
            values = {kv.key: kv.value for kv in self.got["diag"][-1].status[0].values}
        return int(values[key])

    def diag_state(self) -> dict[str, str]:
        with self.lock:
            return {kv.key: kv.value for kv in self.got["diag"][-1].status[0].values} if self.got["diag"] else {}

    def publish(self, cloud, pose=None, msg=None) -> None:  # noqa: ANN001
        from nav_msgs.msg import Odometry

        from mptf_ros.poses import quat_from_matrix
        from mptf_ros.ros.conversions import cloud_to_msg, time_msg

        if pose is not None:
            o = Odometry()
            o.header.stamp, o.header.frame_id, o.child_frame_id = time_msg(cloud.stamp_ns), "odom", "lidar"
            p = o.pose.pose
            p.position.x, p.position.y, p.position.z = (float(v) for v in pose[:3, 3])
            p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quat_from_matrix(pose[:3, :3])
            self.odom.publish(o)
        self.clouds.publish(msg if msg is not None else cloud_to_msg(cloud.xyz, cloud.intensity, cloud.stamp_ns))

    def call_save(self, timeout: float = 30.0):  # noqa: ANN201
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, "/place_recognizer/save_database")
        assert client.wait_for_service(timeout_sec=timeout), "save service never appeared"
        future = client.call_async(Trigger.Request())
        wait_for(future.done, timeout, "the save service reply")
        self.node.destroy_client(client)
        return future.result()

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.thread.join(timeout=10)
        self.node.destroy_node()
        rclpy.try_shutdown()


def malformed_messages(cloud) -> list:  # noqa: ANN001
    """One message of each malformed kind and one too-sparse cloud."""
    from sensor_msgs.msg import PointField

    from mptf_ros.ros.conversions import cloud_to_msg

    short = cloud_to_msg(cloud.xyz, cloud.intensity, cloud.stamp_ns)
    short.data = bytes(short.data)[:-7]  # data length not matching
    no_z = cloud_to_msg(cloud.xyz, cloud.intensity, cloud.stamp_ns)
    no_z.fields = [f for f in no_z.fields if f.name != "z"]  # missing z
    bad_type = cloud_to_msg(cloud.xyz, cloud.intensity, cloud.stamp_ns)
    bad_type.fields = [PointField(name=f.name, offset=f.offset, datatype=42 if f.name == "x" else f.datatype, count=1)
                       for f in bad_type.fields]  # unknown datatype
    sparse = cloud_to_msg(cloud.xyz[:500], cloud.intensity[:500], cloud.stamp_ns)
    return [short, no_z, bad_type, sparse]


@pytest.fixture(scope="module")
def drive():  # noqa: ANN201
    return drive_clouds(laps=2, side=30.0)


def test_node_end_to_end(ros_env: dict[str, str], tmp_path: Path, drive) -> None:  # noqa: ANN001
    from mptf_ros.database import DescriptorDatabase
    from mptf_ros.loop_candidates import decode

    clouds, poses = drive
    lap = len(clouds) // 2
    frame_of = {round(c.stamp_s, 3): i for i, c in enumerate(clouds)}
    db_path = tmp_path / "map.mptfdb"
    params = dict(descriptor="scan_context", database_path=str(db_path), lio_sam_compat=True, odom_topic="/odom",
                  exclude_recent_s=20.0, exclude_recent_frames=10, save_every_n_keyframes=0)
    proc = start_node(ros_env, **params)
    peer = Peer()
    try:
        wait_for(lambda: peer.node.count_subscribers("/points") > 0 and peer.node.count_subscribers("/odom") > 0
                 and peer.node.count_publishers("/mptf/loop_candidates") > 0, 60, "the node's endpoints", proc)
        sent = 0
        for i, (cloud, pose) in enumerate(zip(clouds, poses)):
            if i == lap + 5:  # a burst of bad clouds in the middle of the revisit
                for bad in malformed_messages(cloud):
                    peer.publish(cloud, msg=bad)
                    sent += 1
                    time.sleep(0.1)  # the node keeps only the newest cloud: give it time for each
            peer.publish(cloud, pose)
            sent += 1
            time.sleep(0.15)
        handled = lambda: peer.diag_value("clouds") + peer.diag_value("malformed") + peer.diag_value("dropped")  # noqa: E731
        # best effort: a cloud may be lost on the way; then every received one must be handled
        settled = lambda: peer.diag_value("received") >= sent - 5 and handled() == peer.diag_value("received")  # noqa: E731
        wait_for(settled, 60, "every cloud handled", proc, peer.diag_state)
        n_diag = peer.count("diag")
        wait_for(lambda: peer.count("diag") >= n_diag + 2, 10, "two more diagnostics", proc)
        assert settled(), peer.diag_state()
        dropped = sent - peer.diag_value("clouds") - peer.diag_value("malformed")  # in the node or on the way
        assert dropped <= sent // 2, f"{dropped} of {sent} clouds dropped"  # busy CPUs: GICP may lag
        assert peer.diag_value("malformed") + peer.diag_value("skipped_sparse") >= 4 - dropped
        assert peer.diag_value("keyframes") == peer.diag_value("clouds") - peer.diag_value("skipped_sparse")

        cands = [c for msg in peer.got["cands"] for c in decode(msg)]
        best = {}
        for c in cands:
            best.setdefault(int(c.query_id), c)
        pairs = [(frame_of[round(c.query_stamp, 3)], frame_of[round(c.match_stamp, 3)], c) for c in best.values()]
        revisits = [(q, m, c) for q, m, c in pairs if q >= lap]
        true = [(q, m, c) for q, m, c in revisits if np.linalg.norm(poses[q][:3, 3] - poses[m][:3, 3]) < 4.0]
        assert len(true) >= 0.4 * lap and len(true) >= 0.9 * len(revisits)
        assert any(q > lap + 5 for q, _, _ in true), "no candidates after the malformed burst"
        c = true[0][2]
        assert 0.3 <= c.fitness <= 1.0 and c.has_pose  # GICP verification is on by default
        # LIO-SAM form: [query_stamp, match_stamp] of the best candidate, one per candidate message
        assert peer.count("lio") == peer.count("cands")
        lio = [list(m.data) for m in peer.got["lio"]]
        assert all(len(x) == 2 for x in lio)
        first = decode(peer.got["cands"][0])[0]
        assert lio[0] == [first.query_stamp, first.match_stamp]
        assert peer.count("markers") == peer.count("cands") and len(peer.got["markers"][-1].markers[0].points) >= 2

        keyframes = peer.diag_value("keyframes")
        reply = peer.call_save()
        assert reply.success, reply.message
        db = DescriptorDatabase.load(db_path)
        assert len(db) == keyframes and db.next_keyframe_id == keyframes
        out = stop_node(proc)
        assert proc.returncode == 0, out
        assert f"saved {keyframes} keyframes" in out

        # restart: the node loads the map and keeps numbering from it
        with peer.lock:
            peer.got["diag"].clear()
        proc = start_node(ros_env, **params)
        wait_for(lambda: peer.node.count_subscribers("/points") > 0 and peer.diag_value("database_size") == keyframes,
                 60, "the restarted node with the saved map", proc)
        before = peer.count("cands")
        for cloud, pose in zip(clouds[2:8], poses[2:8]):
            later = type(cloud)(cloud.xyz, cloud.intensity, stamp_ns=cloud.stamp_ns + 120_000_000_000)
            peer.publish(later, pose)
            time.sleep(0.1)
        wait_for(lambda: peer.count("cands") > before and peer.diag_value("clouds") == 6, 60,
                 "the restarted node's candidates", proc, peer.diag_state)
        new = decode(peer.got["cands"][before])[0]
        assert int(new.query_id) >= keyframes and frame_of[round(new.match_stamp, 3)] % lap < 12
        # the map's keyframe clouds were saved beside it: its matches are verified after a restart
        assert new.has_pose and 0.3 <= new.fitness <= 1.0
        from test_node_stops import map_is_whole

        assert map_is_whole(db_path) == keyframes
        reply = peer.call_save()
        assert reply.success and f"saved {keyframes + 6} keyframes" in reply.message
        ids = sorted(DescriptorDatabase.load(db_path).keyframe_ids.tolist())
        assert ids[-6:] == list(range(keyframes, keyframes + 6))
    finally:
        out = stop_node(proc)
        peer.close()
    assert proc.returncode == 0, out


def test_missing_model_stops_the_node_with_one_line(ros_env: dict[str, str], tmp_path: Path) -> None:
    proc = start_node(ros_env, descriptor="mptf", model_path=str(tmp_path / "missing.pt"))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and "missing.pt" in lines[0] and "not found" in lines[0], out
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"\x00not torchscript")
    proc = start_node(ros_env, descriptor="mptf", model_path=str(broken))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "cannot load model" in out and len(out.strip().splitlines()) == 1, out
    # a model file that loads but whose network gives NaN used to be accepted; every cloud failed
    import torch

    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript
    from mptf_ros.sensors.sensor_config import SensorConfig

    net = MPTFNet(ModelConfig.small()).eval()
    with torch.no_grad():
        next(net.parameters()).fill_(float("nan"))
    nan_model = tmp_path / "nan.pt"
    export_torchscript(net, nan_model, SensorConfig.nuscenes())
    proc = start_node(ros_env, descriptor="mptf", model_path=str(nan_model))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "non-finite" in out and len(out.strip().splitlines()) == 1, out


def wait_handled(peer: Peer, n: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until the node has described or refused ``n`` clouds (its diagnostics say so)."""
    wait_for(lambda: peer.diag_value("clouds") + peer.diag_value("malformed") >= n, timeout,
             f"{n} clouds handled", proc, peer.diag_state)


def test_fault_injection_counts_every_bad_input_exactly(ros_env: dict[str, str], drive) -> None:  # noqa: ANN001
    """A long interleaved stream of good, malformed, degenerate and sparse clouds and
    non-finite odometry: every one is counted where it belongs, nothing degenerate enters the
    map, and the candidates are those of the same clouds processed in turn."""
    from test_gate import degenerate_clouds

    from mptf_ros.config import RecognizerConfig
    from mptf_ros.loop_candidates import decode, to_rows
    from mptf_ros.recognizer import PlaceRecognizer
    from mptf_ros.sensors.pointcloud import Cloud

    clouds, poses = drive
    params = dict(descriptor="scan_context", odom_topic="/odom", exclude_recent_s=20.0, exclude_recent_frames=10,
                  diagnostics_period_s=0.1, log_throttle_s=0.0)
    degenerate = list(degenerate_clouds(3000).values())  # within 1.5 m (degenerate), at the origin, beyond range (sparse)
    expected = dict(malformed=0, skipped_degenerate=0, skipped_sparse=0, odom_refused=0, keyframes=0)
    feed: list[tuple[Cloud | None, object, np.ndarray | None, bool]] = []  # (cloud, msg, pose, nan_odom)
    for i, (cloud, pose) in enumerate(zip(clouds, poses)):
        kind = i % 8
        if kind == 2:
            feed.append((None, malformed_messages(cloud)[(i // 8) % 3], None, False))
            expected["malformed"] += 1
        elif kind == 5:
            bad = degenerate[(i // 8) % 3]
            feed.append((Cloud(bad.xyz, bad.intensity, cloud.stamp_ns), None, pose, False))
            expected["skipped_degenerate" if (i // 8) % 3 == 0 else "skipped_sparse"] += 1
        elif kind == 7:
            feed.append((Cloud(cloud.xyz[:500], cloud.intensity[:500], cloud.stamp_ns), None, pose, False))
            expected["skipped_sparse"] += 1
        else:
            nan_odom = i % 11 == 0
            feed.append((cloud, None, pose, nan_odom))
            expected["keyframes"] += 1
            expected["odom_refused"] += nan_odom
    proc = start_node(ros_env, **params)
    peer = Peer()
    try:
        wait_for(lambda: peer.clouds.get_subscription_count() > 0 and peer.odom.get_subscription_count() > 0
                 and peer.diag_value("clouds") == 0, 60, "the node's endpoints", proc)
        for n, (cloud, msg, pose, nan_odom) in enumerate(feed, start=1):
            if msg is not None:
                peer.clouds.publish(msg)
            else:
                peer.publish(cloud, np.full((4, 4), np.nan) if nan_odom else pose)
            wait_handled(peer, n, proc)
        wait_for(lambda: peer.diag_value("verification_queue") == 0 and peer.diag_value("keyframes") == expected["keyframes"],
                 60, "the verification queue to drain", proc, peer.diag_state)
        time.sleep(0.5)  # the last candidates on their way
        state = peer.diag_state()
        got = {k: int(state[k]) for k in expected}
        assert got == expected, state
        assert int(state["received"]) == len(feed) and int(state["dropped"]) == 0 and int(state["failed"]) == 0
        assert int(state["no_pose"]) == expected["odom_refused"]  # those clouds went on without a pose
        assert int(state["database_size"]) == expected["keyframes"]
        live = [c for m in peer.got["cands"] for c in decode(m)]
    finally:
        out = stop_node(proc)
        peer.close()
    assert proc.returncode == 0, out
    assert "refusing an odometry message" in out and "skipping a degenerate cloud" in out
    # the same clouds in turn through the core give the very same candidates
    rec = PlaceRecognizer.from_config(RecognizerConfig(**{k: v for k, v in params.items()
                                                          if k not in ("diagnostics_period_s",)}))
    in_turn = []
    for cloud, _msg, pose, nan_odom in feed:
        if cloud is not None:
            in_turn += rec.process(cloud, None if nan_odom else pose)
    assert len(live) > 10 and any(c.has_pose for c in live)
    np.testing.assert_array_equal(to_rows(live), to_rows(in_turn))  # NaN where not estimated, on both sides


@pytest.mark.parametrize("param,value,message", [
    ("cpu_threads", "100000", "cpu_threads must lie in"),
    ("cloud_topic", "'bad topic!'", "is not a valid ROS topic name"),
    ("verification.voxel_size", "1e-6", "verification.voxel_size must lie in"),
])
def test_bad_parameters_stop_the_node_with_one_line(ros_env: dict[str, str], param: str, value: str, message: str) -> None:
    proc = subprocess.Popen([str(EXE), "--ros-args", "-p", "descriptor:=scan_context", "-p", f"{param}:={value}"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    out, _ = proc.communicate(timeout=60)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert proc.returncode == 1 and len(lines) == 1 and message in lines[0], out


def test_a_fifo_as_database_path_is_refused_at_start(ros_env: dict[str, str], tmp_path: Path) -> None:
    import os

    fifo = tmp_path / "f.mptfdb"
    os.mkfifo(fifo)
    proc = start_node(ros_env, descriptor="scan_context", database_path=str(fifo))
    out, _ = proc.communicate(timeout=60)  # used to hang here, reading the FIFO
    assert proc.returncode == 1 and "is a FIFO, not a regular file" in out and len(out.strip().splitlines()) == 1, out


def test_live_node_keeps_up_with_the_shipped_model(ros_env: dict[str, str], tmp_path: Path) -> None:
    """The shipped model with verification on, fed a short synthetic drive and its odometry at
    10 Hz over DDS (every cloud a keyframe): the node keeps up (the README's figure is the long drive of
    `mptf bench live`), and finds what an offline replay of the same bag finds."""
    from mptf_ros.bench.live import run_live_bench
    from mptf_ros.cli.replay import demo_frames
    from mptf_ros.config import RecognizerConfig
    from mptf_ros.model.shipped import shipped_model_path
    from mptf_ros.replay import replay
    from mptf_ros.sensors.sensor_config import SensorConfig
    from mptf_ros.world import write_rosbag

    if not shipped_model_path().is_file():
        pytest.skip("the shipped model is not in this checkout")
    bag = tmp_path / "drive"
    write_rosbag(bag, demo_frames(160), SensorConfig.nuscenes())  # 0.5 s apart: rate 5 is 10 Hz; revisits from ~110
    # The defaults a user runs (one torch thread beside the GICP worker here), with odometry:
    # the bench plays the bag's /odom beside the clouds, and every cloud finds its pose.
    cfg = RecognizerConfig(odom_topic="/odom")
    offline = replay(bag, cfg, progress=False).summary["evaluation"]
    live = run_live_bench(bag, cfg, rate=5.0, echo=lambda line: None)
    ev = live["evaluation"]
    # a floor, not a figure: 25 revisits; the shipped file finds 7 of them offline (6 at 0.8 before
    # it carried its threshold, the file before its cross-sensor whitening 8); long drives: docs/sensors.md
    assert offline["recall"] >= 0.2 and offline["precision"] == 1.0
    assert live["dropped_share"] < 0.05 and live["no_pose"] == 0, live
    assert ev["precision"] == 1.0 and ev["recall"] >= offline["recall"] - 0.1, (live, offline)


def test_the_first_cloud_settles_the_sensor(ros_env: dict[str, str]) -> None:
    """sensor: auto detects the preset from the first cloud and says so; an explicit preset
    the clouds do not fit stops the node with one line instead of projecting them wrongly."""
    from conftest import real_scan_path

    from mptf_ros.ros.conversions import cloud_to_msg
    from mptf_ros.sensors.pointcloud import load_scan

    kitti = load_scan(real_scan_path("kitti"), "kitti")
    msg = cloud_to_msg(kitti.xyz, kitti.intensity, 1_000_000_000)

    def until(cond: Callable[[], bool], proc: subprocess.Popen) -> None:
        """Publish the cloud again every second until ``cond`` (best effort: one may be lost)."""
        deadline = time.monotonic() + 60
        while not cond() and proc.poll() is None and time.monotonic() < deadline:
            peer.clouds.publish(msg)
            for _ in range(50):
                if cond() or proc.poll() is not None:
                    break
                time.sleep(0.02)

    peer = Peer()
    proc = start_node(ros_env, descriptor="scan_context")
    try:
        wait_for(lambda: peer.clouds.get_subscription_count() > 0, 60, "the node's subscription", proc)
        until(lambda: peer.diag_value("clouds") >= 1, proc)
        out = stop_node(proc)
        assert proc.returncode == 0 and "sensor detected" in out and "-> kitti" in out, out
        proc = start_node(ros_env, descriptor="mptf", sensor="nuscenes", cpu_threads=1)
        wait_for(lambda: peer.clouds.get_subscription_count() > 0, 60, "the node's subscription", proc)
        until(lambda: False, proc)  # until the node exits
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 1, out
        assert "place_recognizer: the clouds do not fit sensor nuscenes" in out and "-> kitti" in out, out
    finally:
        if proc.poll() is None:
            stop_node(proc)
        peer.close()
