"""Offline replay of a bag through the same :class:`PlaceRecognizer` the node runs.

Iterates the bag with :class:`~mptf_ros.datasets.rosbag.BagClouds` (the rosbag dataset
reader's topic rule, poses and stamp matching: rosbag2 ``.mcap`` and ``.db3`` and ROS 1 bags
through ``rosbags``, no ROS install), feeds the recognizer and writes a results folder:

- ``candidates.csv``: the 14 fields of every candidate, best first per keyframe;
- ``summary.json``: counters, timings and, when poses are known, precision and recall of the
  top-1 candidates against the ground truth (a true loop lies within ``radius`` metres);
- ``trajectory.png``: the trajectory with the loop closures (green true, red false);
- ``config.yaml``: the exact configuration used (loadable with ``--config``);
- optionally ``candidates_bag/``: a rosbag2 (MCAP) with ``/mptf/loop_candidates``.

No ROS import here: the messages are the ``rosbags`` ones.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.config import CANDIDATES_TOPIC, RecognizerConfig
from mptf_ros.config_files import render_yaml
from mptf_ros.datasets.base import DatasetError
from mptf_ros.datasets.rosbag import BagClouds
from mptf_ros.evaluation.loops import (
    evaluate,
    evaluate_localization,
    map_frame_in_truth,
    map_keyframe_truth,
    plot_trajectory,
)
from mptf_ros.loop_candidates import FIELDS, LoopCandidate
from mptf_ros.map_pose import MapPose, best_map_pose
from mptf_ros.poses import invert
from mptf_ros.live import LivePipeline, PipelineCounters, run_counters
from mptf_ros.recognizer import Keyframe, PlaceRecognizer

__all__ = ["ReplayError", "ReplayResult", "replay", "write_results", "write_candidates_bag"]



class ReplayError(ValueError):
    """The bag cannot be replayed as asked (missing file, no or ambiguous cloud topic, ...)."""


@dataclass
class ReplayResult:
    """What a replay found: candidates, the keyframes (id, stamp, ground-truth or odometry
    position) and the summary written to ``summary.json``."""

    candidates: list[LoopCandidate] = field(default_factory=list)
    keyframes: list[tuple[int, float, np.ndarray | None]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    out_dir: Path | None = None


class _Collector:
    """Gathers what the recognizer produced, keyframe by keyframe (in keyframe order)."""

    def __init__(self, lidar_to_base: np.ndarray, localization: bool = False) -> None:
        self.result = ReplayResult()
        self.localization = localization
        self.map_poses: list[MapPose] = []  # localization: the robot's pose in the map per verified keyframe
        self.frames: list[tuple[int, list[LoopCandidate]]] = []
        self.odometry: list[tuple[float, np.ndarray]] = []  # base-frame poses, as the candidates are
        self.critical_ms: list[float] = []
        self.verify_ms: list[float] = []
        self.lidar_to_base = lidar_to_base
        self.gt_poses: dict[int, np.ndarray] = {}  # keyframe id -> ground-truth LiDAR pose

    def __call__(self, keyframe: Keyframe, cands: list[LoopCandidate], verified: bool, poses: Any) -> None:
        odom, gt = poses
        where = gt if gt is not None else odom
        self.result.keyframes.append((keyframe.id, keyframe.stamp_s, None if where is None else where[:3, 3].copy()))
        if gt is not None:
            self.gt_poses[keyframe.id] = gt
        ms = keyframe.ms
        self.critical_ms.append(sum(v for k, v in ms.items() if k != "verify"))
        if "verify" in ms:
            self.verify_ms.append(ms["verify"])
        if cands:
            self.result.candidates += cands
            self.frames.append((keyframe.cloud.stamp_ns, cands))
            if self.localization:
                found = best_map_pose(keyframe, cands, self.lidar_to_base)
                if found is not None:
                    self.map_poses.append(found)

    def pose(self, stamp_s: float, odom: np.ndarray | None) -> None:
        if odom is not None:
            self.odometry.append((stamp_s, odom @ invert(self.lidar_to_base)))


def replay(
    bag: str | Path,
    cfg: RecognizerConfig,
    out_dir: str | Path | None = None,
    topic: str | None = None,
    odom_topic: str | None = None,
    gt_topic: str | None = None,
    output_bag: bool = False,
    radius: float = 9.0,
    progress: bool = True,
    recognizer: PlaceRecognizer | None = None,
    rate: float | None = None,
    log: Callable[[str], Any] | None = None,
    map_bag: str | Path | None = None,
    initial_pose: str | None = None,
) -> ReplayResult:
    """Replay ``bag`` through a recognizer built from ``cfg`` and write the results folder
    (when ``out_dir`` is given). Odometry poses feed the keyframe policy; ground truth (or the
    odometry when there is none) grades the candidates.

    ``rate`` None: every cloud is processed in turn (describe, then verify). ``rate`` R > 0:
    the clouds are handed over at R times the bag's pace to the node's own pipeline
    (:class:`~mptf_ros.live.LivePipeline`: the newest cloud wins, verification in its own
    thread with a bounded queue), so the dropped clouds and the candidate latency are what the
    node would see live. A cloud that cannot be processed is skipped and counted
    (``failed_clouds``); in mapping mode with ``database_path`` set the map is saved
    atomically at the end. ``map_bag``: in localization mode, the bag the map was made from;
    its ground truth grades the matches (precision, recall, pose errors). ``initial_pose``: in
    localization mode, where the robot starts in the map, as the node's ``initial_pose_topic``
    hears it: ``"x,y,z,roll,pitch,yaw"`` (m, rad; the base frame in the map) or ``"truth"``
    (with ``map_bag``: the first cloud's ground truth laid into the map frame by the map
    keyframes, as the grading does; what an operator's click gives, to within its error).
    """
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise ReplayError(f"--rate must be a positive number, got {rate}")
    try:
        source = BagClouds(bag, topic, odom_topic or cfg.odom_topic or None, gt_topic, cfg.intensity_field or None,
                           cfg.odom_tolerance_s, cfg.lidar_to_base)
    except DatasetError as err:
        raise ReplayError(str(err)) from err
    detection = None
    if recognizer is None:
        from mptf_ros.descriptors import check_model_file
        from mptf_ros.sensors.resolve import resolve_sensor

        check_model_file(cfg)
        cfg, detection = resolve_sensor(cfg, source.first_messages())  # sensor: auto -> the preset found
        if log is not None:
            log(detection)
    # Paced like the node, verification runs in a worker process as the node's does.
    rec = recognizer or PlaceRecognizer.from_config(cfg, log, verifier_process=rate is not None)
    try:
        collect = _Collector(source.lidar_to_base, localization=rec.mode == "localization")
        iterator: Any = source
        if initial_pose is not None:
            iterator = _seeded(source, rec, _initial_pose(initial_pose, rec, map_bag, gt_topic, source.lidar_to_base))
        if progress:
            from tqdm import tqdm

            iterator = tqdm(source, total=len(source), unit="cloud", desc="replay", dynamic_ncols=True)
        started = time.perf_counter()
        failures: list[str] = []
        if rate is None:
            failed = _replay_in_turn(rec, iterator, collect, failures)
            counters = run_counters(rec.stats)
        else:
            pipeline = _replay_paced(rec, iterator, collect, cfg, rate, failures)
            counters = run_counters(rec.stats, pipeline)
            failed = counters.pop("failed")
            counters.pop("malformed")  # the bag reader counts malformed clouds (malformed_clouds)
        elapsed = time.perf_counter() - started
        result = collect.result
        summary: dict[str, Any] = {
            "bag": str(Path(bag)),
            "topic": source.topic,
            "odom_topic": source.odom_topic,
            "ground_truth_topic": source.gt_topic,
            "descriptor": rec.descriptor.name,
            "sensor": cfg.sensor,
            "projection_geometry": rec.descriptor.sensor.name,
            "sensor_detection": detection,
            "model_sha256": rec.descriptor.model_sha256,
            "distance_threshold": rec.distance_threshold,
            "rate": rate,
            "initial_pose": initial_pose,
            "clouds_in_bag": len(source),
            "malformed_clouds": source.bad,
            "failed_clouds": failed,
            "refused_poses": source.refused_poses,
            **counters,
            "database_size": len(rec.database),
            "seconds": round(elapsed, 3),
            **_percentiles("critical_path_ms", collect.critical_ms),
            **_percentiles("verify_ms", collect.verify_ms),
            **_percentiles("keyframe_ms", [a + b for a, b in zip(collect.critical_ms, collect.verify_ms)]
                           if collect.verify_ms else collect.critical_ms),
        }
        if source.errors:
            summary["malformed_examples"] = source.errors
        if failures:
            summary["failure_examples"] = failures
        if rec.mode == "mapping":
            summary["evaluation"] = evaluate(result.keyframes, result.candidates, radius, cfg.exclude_recent_s,
                                             cfg.exclude_recent_frames, "ground_truth" if source.gt_topic else "odometry")
        elif map_bag is not None and collect.gt_poses:
            summary["evaluation"] = evaluate_localization(collect.gt_poses, result.keyframes, rec.database,
                                                          BagClouds(map_bag, gt_topic=gt_topic), result.candidates,
                                                          radius, lidar_to_base=collect.lidar_to_base,
                                                          map_poses=collect.map_poses)
        else:
            summary["evaluation"] = None  # matches are in another session's map: give map_bag
        if cfg.database_path and rec.mode == "mapping":
            rec.save_database(cfg.database_path)  # atomic; a failure raises: a map is never lost silently
            summary["database_saved"] = str(cfg.database_path)
        result.summary = summary
        if out_dir is not None:
            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
            if collect.odometry and any(c.has_pose for c in result.candidates):
                summary["optimized_trajectory"] = str(write_optimized_trajectory(out, collect.odometry, result.candidates))
            if output_bag:
                write_candidates_bag(out / "candidates_bag", collect.frames, cfg.candidates_topic)
                summary["output_bag"] = str(out / "candidates_bag")
            if rec.mode == "localization":
                summary["map_poses"] = str(write_map_poses(out / "map_poses.tum", collect.map_poses))
            result.out_dir = write_results(out, result, cfg)
    finally:
        if recognizer is None:
            rec.close()
    return result


def _initial_pose(spec: str, rec: PlaceRecognizer, map_bag: str | Path | None, gt_topic: str | None,
                  lidar_to_base: np.ndarray) -> Any:
    """``initial_pose``'s base pose in the map: a function of the first cloud's ground truth."""
    from mptf_ros.poses import pose_from_xyzrpy

    if rec.mode != "localization":
        raise ReplayError("--initial-pose is for a config with mode: localization")
    if spec.strip() != "truth":
        try:
            values = [float(v) for v in spec.replace(",", " ").split()]
            pose = pose_from_xyzrpy(values)
        except ValueError as err:
            raise ReplayError(f"--initial-pose must be 'truth' or six numbers x,y,z,roll,pitch,yaw, got {spec!r}") from err
        return lambda gt: pose
    if map_bag is None:
        raise ReplayError("--initial-pose truth needs --map-bag (the ground truth of the map's bag)")
    align = map_frame_in_truth(rec.database, map_keyframe_truth(rec.database, BagClouds(map_bag, gt_topic=gt_topic)))
    if align is None:
        raise ReplayError("--initial-pose truth: the map keyframes have no poses to lay onto the ground truth")

    def from_truth(gt: np.ndarray | None) -> np.ndarray:
        if gt is None:
            raise ReplayError("--initial-pose truth: the first cloud has no ground-truth pose")
        return invert(align) @ gt @ invert(lidar_to_base)

    return from_truth


def _seeded(clouds: Any, rec: PlaceRecognizer, pose_of: Any) -> Any:
    """The clouds, the recognizer told where the robot is (``seed_pose``) before the first."""
    first = True
    for cloud, odom, gt in clouds:
        if first:
            rec.seed_pose(pose_of(gt), cloud.stamp_s, odom)
            first = False
        yield cloud, odom, gt


def _replay_in_turn(rec: PlaceRecognizer, clouds: Any, collect: _Collector, failures: list[str]) -> int:
    """Every cloud through describe and verify, one after the other; returns the failures."""
    failed = 0
    for cloud, odom, gt in clouds:
        collect.pose(cloud.stamp_s, odom)
        try:
            keyframe = rec.describe(cloud, odom)
            if keyframe is not None:
                collect(keyframe, rec.verify(keyframe), True, (odom, gt))
        except Exception as err:  # noqa: BLE001 - skip and count the cloud, like the node
            failed += 1
            if len(failures) < 10:
                failures.append(f"cloud at {cloud.stamp_s:.3f} s: {type(err).__name__}: {err}")
    return failed


def _replay_paced(rec: PlaceRecognizer, clouds: Any, collect: _Collector, cfg: RecognizerConfig, rate: float,
                  failures: list[str]) -> PipelineCounters:
    """The clouds handed to the node's pipeline at ``rate`` times the bag's pace; its counters."""
    def warn(text: str) -> None:
        if text.startswith(("processing", "verifying")) and len(failures) < 10:
            failures.append(text)

    pipeline = LivePipeline(rec, lambda item: item, collect, queue_size=cfg.verification.queue_size,
                            on_overflow=cfg.verification.on_overflow, warn=warn).start()
    wall0 = stamp0 = None
    for cloud, odom, gt in clouds:
        collect.pose(cloud.stamp_s, odom)
        if wall0 is None:
            wall0, stamp0 = time.monotonic(), cloud.stamp_s
        delay = wall0 + (cloud.stamp_s - stamp0) / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pipeline.submit((cloud, odom, (odom, gt)))
    pipeline.stop(drain=True, timeout=600.0)
    return pipeline.counters


def _percentiles(name: str, values: list[float]) -> dict[str, float | None]:
    if not values:
        return {f"{name}_median": None, f"{name}_p95": None}
    return {f"{name}_median": round(float(np.median(values)), 3), f"{name}_p95": round(float(np.percentile(values, 95)), 3)}


def write_optimized_trajectory(out: Path, odometry: list[tuple[float, np.ndarray]], candidates: list[LoopCandidate]) -> Path:
    """Run the pose graph offline (odometry between-factors, robust loop factors from the
    verified candidates) and write the optimised keyframe trajectory as TUM (evo reads it)."""
    from mptf_ros.mapping.loop_closure_graph import optimise_trajectory

    return optimise_trajectory(odometry, candidates).write_tum(out / "optimized_trajectory.tum")


def write_map_poses(path: Path, map_poses: list[MapPose]) -> Path:
    """TUM lines ``stamp x y z qx qy qz qw``: the robot's pose in the map per verified keyframe."""
    from mptf_ros.poses import quat_from_matrix

    with path.open("w") as fh:
        for mp in map_poses:
            x, y, z = (float(v) for v in mp.pose[:3, 3])
            q = quat_from_matrix(mp.pose[:3, :3])
            fh.write(f"{mp.stamp_s:.9f} {x:.6f} {y:.6f} {z:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
    return path


def write_results(out: Path, result: ReplayResult, cfg: RecognizerConfig) -> Path:
    """candidates.csv, summary.json, config.yaml and (with positions) trajectory.png."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / "candidates.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(FIELDS)
        for c in result.candidates:
            w.writerow([_csv_value(getattr(c, f)) for f in FIELDS])
    (out / "config.yaml").write_text(render_yaml(cfg, ros=False))
    if result.keyframes and all(p is not None for _, _, p in result.keyframes):
        plot_trajectory(out / "trajectory.png", result, float((result.summary.get("evaluation") or {}).get("radius_m", 9.0)))
        result.summary["plot"] = str(out / "trajectory.png")
    (out / "summary.json").write_text(json.dumps(result.summary, indent=2) + "\n")
    return out


def _csv_value(v: float) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if float(v).is_integer() and abs(v) < 2**53:
        return str(int(v))
    return repr(float(v))


def write_candidates_bag(path: Path, frames: list[tuple[int, list[LoopCandidate]]], topic: str = CANDIDATES_TOPIC) -> None:
    """A rosbag2 (MCAP) with one loop-candidates message on ``topic`` per keyframe with
    candidates, stamped with the cloud's time."""
    import shutil

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from mptf_ros.loop_candidates import LABEL, ROWS_LABEL, to_rows

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    msgtype = "std_msgs/msg/Float64MultiArray"
    if path.exists():
        shutil.rmtree(path)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=ts)
        for frame_ns, cands in frames:
            rows = to_rows(cands)
            k, nf = rows.shape
            dims = [T["std_msgs/msg/MultiArrayDimension"](label=ROWS_LABEL, size=k, stride=k * nf),
                    T["std_msgs/msg/MultiArrayDimension"](label=LABEL, size=nf, stride=nf)]
            msg = T[msgtype](layout=T["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0),
                             data=rows.reshape(-1).astype(np.float64))
            writer.write(conn, int(frame_ns), ts.serialize_cdr(msg, msgtype))
