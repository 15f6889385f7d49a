"""``mptf bench live``: the ``place_recognizer`` node fed a bag at sensor rate, graded like replay.

What a replay reports is not what the node does live: the node drops the clouds that arrive
while it is busy. This benchmark starts the installed ``place_recognizer`` executable, plays
the bag's clouds to it over real DDS at ``rate`` times the bag's pace (our own player: the
clouds re-sent as x, y, z, intensity PointCloud2; with ``odom_topic`` set, the bag's odometry
as nav_msgs/Odometry just before each cloud), records ``/mptf/loop_candidates`` and
``/diagnostics``, stops the node and grades the candidates against the bag's ground truth with
:func:`mptf_ros.replay.evaluate`, over every cloud of the bag (a dropped cloud is a revisit
the node did not find). The same config can be replayed with ``mptf replay --config`` for the
offline figure.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.config import RecognizerConfig, flatten
from mptf_ros.datasets.rosbag import BagClouds
from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.replay import evaluate

__all__ = ["run_live_bench"]


def _node_args(cfg: RecognizerConfig) -> list[str]:
    args = [str(Path(sys.executable).parent / "place_recognizer"), "--ros-args"]
    defaults = flatten(RecognizerConfig())
    for name, value in flatten(cfg).items():
        if value == defaults[name]:
            continue
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, list):
            text = "[" + ",".join(repr(float(v)) for v in value) + "]"
        elif isinstance(value, str):
            text = value if value else "''"
        else:
            text = repr(value)
        args += ["-p", f"{name}:={text}"]
    return args


def run_live_bench(bag: str | Path, cfg: RecognizerConfig, rate: float = 1.0, radius: float = 9.0,
                   out: Path | None = None, echo: Callable[[str], Any] = print, timeout_s: float = 600.0,
                   map_bag: str | Path | None = None) -> dict[str, Any]:
    """Play ``bag`` to a fresh node built from ``cfg`` (with ``cfg.odom_topic``, the bag's
    odometry too, each pose just before its cloud); return (and write to ``out``) the summary.
    ``map_bag``: ``cfg`` localises in its ``database_path``, a map made from that bag; graded
    with :func:`~mptf_ros.evaluation.loops.evaluate_localization` as ``mptf replay --map-bag``."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float64MultiArray

    from mptf_ros.loop_candidates import decode
    from mptf_ros.poses import invert, pose_from_xyzrpy
    from mptf_ros.ros.conversions import cloud_to_msg, odometry_msg
    from mptf_ros.ros.place_recognizer_node import OUTPUT_QOS

    cfg = cfg.replace(diagnostics_period_s=0.5)
    if map_bag is not None and (cfg.mode != "localization" or not cfg.database_path or not Path(cfg.database_path).is_file()):
        raise ValueError("--map-bag needs a config with mode: localization and the map's database_path")
    # With the config's odom_topic the bag's odometry is played too, each pose just before its cloud.
    source = BagClouds(bag, odom_topic=cfg.odom_topic or None, intensity_field=cfg.intensity_field or None,
                       lidar_to_base=cfg.lidar_to_base)
    rows = list(source)
    clouds = [(c, gt) for c, _, gt in rows]
    if not clouds or any(gt is None for _, gt in clouds):
        raise ValueError(f"{bag} needs a ground-truth topic (/ground_truth) for every cloud to be graded")
    proc = subprocess.Popen(_node_args(cfg), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
    reader.start()
    rclpy.init()
    node = rclpy.create_node("mptf_live_bench")
    lock = threading.Lock()
    got: dict[str, list] = {"cands": [], "diag": [], "map_poses": []}
    node.create_subscription(Float64MultiArray, cfg.candidates_topic,
                             lambda m: got["cands"].append((time.monotonic(), m)), OUTPUT_QOS)
    if cfg.mode == "localization":
        from geometry_msgs.msg import PoseWithCovarianceStamped

        node.create_subscription(PoseWithCovarianceStamped, cfg.map_pose_topic, lambda m: got["map_poses"].append(m),
                                 OUTPUT_QOS)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: got["diag"].append(m), OUTPUT_QOS)
    pub = node.create_publisher(PointCloud2, cfg.cloud_topic, qos_profile_sensor_data)
    pub_odom = None
    if cfg.odom_topic:
        from nav_msgs.msg import Odometry

        pub_odom = node.create_publisher(Odometry, cfg.odom_topic, OUTPUT_QOS)
        base_from_lidar = invert(pose_from_xyzrpy(cfg.lidar_to_base))
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()

    def diag() -> dict[str, str]:
        with lock:
            return {kv.key: kv.value for kv in got["diag"][-1].status[0].values} if got["diag"] else {}

    def wait(cond: Callable[[], bool], what: str, limit: float) -> None:
        deadline = time.monotonic() + limit
        while not cond():
            if proc.poll() is not None:
                raise RuntimeError(f"the node exited ({proc.returncode}) while waiting for {what}:\n{''.join(log)}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out waiting for {what}: {diag()}")
            time.sleep(0.02)

    try:
        wait(lambda: pub.get_subscription_count() > 0 and bool(diag()), "the node", 120.0)
        msgs = [cloud_to_msg(c.xyz, c.intensity, c.stamp_ns) for c, _ in clouds]
        odom_msgs = [None if pub_odom is None or odom is None else odometry_msg(odom @ base_from_lidar, c.stamp_ns)
                     for c, odom, _ in rows]

        def play(i: int) -> None:
            if odom_msgs[i] is not None:
                pub_odom.publish(odom_msgs[i])
            pub.publish(msgs[i])

        # The first cloud settles the sensor (and with several shipped models, builds the
        # recognizer): send it until the node is ready, then play the drive from its start.
        settle = time.monotonic() + 120.0
        while diag().get("ready") == "0" and time.monotonic() < settle and proc.poll() is None:
            play(0)
            time.sleep(0.5)
        wait(lambda: diag().get("ready") != "0", "the node to settle the sensor", 5.0)
        echo(f"playing {len(msgs)} clouds of {bag} at {rate:g}x ({(clouds[-1][0].stamp_s - clouds[0][0].stamp_s) / rate:.0f} s)")
        t0, s0 = time.monotonic(), clouds[0][0].stamp_s
        for i, (cloud, _) in enumerate(clouds):
            delay = t0 + (cloud.stamp_s - s0) / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            play(i)
        wait(lambda: int(diag().get("clouds", -1)) + int(diag().get("malformed", 0)) + int(diag().get("dropped", 0))
             >= int(diag().get("received", 1 << 30)) and diag().get("verification_queue") == "0", "the node to finish", timeout_s)
        time.sleep(1.0)  # the last candidates and diagnostics on their way
        state = diag()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    candidates: list[LoopCandidate] = [c for _, m in got["cands"] for c in decode(m)]
    index = {round(c.stamp_s, 6): i for i, (c, _) in enumerate(clouds)}
    keyframes = [(i, c.stamp_s, gt[:3, 3].copy()) for i, (c, gt) in enumerate(clouds)]
    if map_bag is None:
        graded = [LoopCandidate(**{**vars(c), "query_id": index[round(c.query_stamp, 6)],
                                   "match_id": index[round(c.match_stamp, 6)]})
                  for c in candidates if round(c.query_stamp, 6) in index and round(c.match_stamp, 6) in index]
        evaluation = evaluate(keyframes, graded, radius, cfg.exclude_recent_s, cfg.exclude_recent_frames)
    else:  # queries are this bag's clouds, matches the map's keyframe ids
        from mptf_ros.database import DescriptorDatabase
        from mptf_ros.evaluation.loops import evaluate_localization

        graded = [LoopCandidate(**{**vars(c), "query_id": index[round(c.query_stamp, 6)]})
                  for c in candidates if round(c.query_stamp, 6) in index]
        from mptf_ros.map_pose import MapPose
        from mptf_ros.poses import pose_of_msg

        map_poses = []
        for m in got["map_poses"]:  # the node's published poses, graded like replay's map_poses.tum
            stamp = round(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, 6)
            if stamp in index:
                cov = np.array(m.pose.covariance, dtype=np.float64).reshape(6, 6)
                map_poses.append(MapPose(stamp, index[stamp], -1, pose_of_msg(m), cov))
        evaluation = evaluate_localization({i: gt for i, (_, gt) in enumerate(clouds)}, keyframes,
                                           DescriptorDatabase.load(cfg.database_path), BagClouds(map_bag), graded,
                                           radius, lidar_to_base=pose_from_xyzrpy(cfg.lidar_to_base), map_poses=map_poses)
    summary: dict[str, Any] = {
        "bag": str(bag), "rate": rate, "clouds_in_bag": len(clouds), "descriptor": cfg.descriptor,
        "received": int(state["received"]), "dropped": int(state["dropped"]),
        "dropped_share": int(state["dropped"]) / max(len(clouds), 1),
        "keyframes": int(state["keyframes"]), "candidates": len(candidates),
        "verification_dropped": int(state["verification_dropped"]), "published_unverified": int(state["published_unverified"]),
        "verification_queue_peak": int(state["verification_queue_peak"]),
        "odom_topic": cfg.odom_topic, "no_pose": int(state.get("no_pose", 0)),
        "latency_ms_median": float(state["latency_ms_median"]), "latency_ms_p95": float(state["latency_ms_p95"]),
        "evaluation": evaluation,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "live_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        (out / "node.log").write_text("".join(log))
    ev = summary["evaluation"] or {}
    echo(f"live node at {rate:g}x: {summary['dropped']} of {len(clouds)} clouds dropped ({100 * summary['dropped_share']:.1f} %), "
         f"{summary['verification_dropped']} keyframes' candidates dropped unverified; candidate latency "
         f"{summary['latency_ms_median']:.0f} ms median, {summary['latency_ms_p95']:.0f} ms p95")
    revisits = ev.get("keyframes_with_revisit", ev.get("queries_with_revisit"))
    echo(f"top-1 precision {ev.get('precision')}, recall {ev.get('recall')} ({ev.get('true_positives')} true, "
         f"{ev.get('false_positives')} false, {revisits} clouds with a revisit)")
    if ev.get("map_pose_translation_error_median_m") is not None:
        echo(f"map poses published: {ev['map_poses']}; error {ev['map_pose_translation_error_median_m']:.3f} m median, "
             f"{ev['map_pose_translation_error_p95_m']:.3f} m p95, yaw {ev['map_pose_yaw_error_median_deg']:.3f} deg median; "
             f"covariances positive definite: {ev['map_pose_covariances_positive_definite']}")
    if map_bag is not None:
        echo(f"verified poses: translation error median {ev.get('translation_error_median_m')} m, "
             f"p95 {ev.get('translation_error_p95_m')} m")
    return summary
