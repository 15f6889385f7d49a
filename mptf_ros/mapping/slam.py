"""Offline SLAM of bags: odometry, loop closures from the place recognizer, a robust pose graph,
and the files a user opens (``mptf slam``).

Per bag (a *session*): odometry from the bag's ``nav_msgs/Odometry`` topic when given, else
KISS-ICP on the clouds (:class:`mptf_ros.mapping.odometry.LidarOdometry`, deskewed with per-point
times when the layout has them); every cloud goes through one :class:`PlaceRecognizer` (the
node's core, with GICP verification) fed with the odometry poses, so keyframes come by
travelled distance and candidates carry ``T_match_query``. The keyframes and the verified
loops make a batch GTSAM pose graph under a robust kernel (Cauchy by default).

Several bags are several sessions in one map. The recognizer's database spans all of them, so
a later session finds loops into the earlier ones. Each session keeps its own odometry chain
(its own odometry frame). Session 0 fixes the map frame. A later session is placed by its
loops into the sessions placed before it: each such loop proposes a map-from-odometry offset
for the session, and the offset that most loops agree on (``session_loops`` at least, within
3 m and 3 degrees) starts the session's chain under a weak prior. Then the loops and the
robust kernel take over. A session that no offset fits well enough stays out of the map, and
the summary says so.

Outputs (``mptf_ros.mapping.slam_files.write_results``): ``odometry.tum`` / ``optimized.tum`` (TUM ``stamp x y z qx qy qz
qw``, every cloud's LiDAR pose; the optimised pose of a cloud is its odometry pose corrected
like the keyframes around it), the same as ``*.kitti`` (3x4 row major), ``loops.csv``,
``map.ply`` (the keyframe clouds in the optimised frame, voxelised), ``trajectory.png`` and
``summary.json`` (with evo APE / RPE against the ground truth when the bag has it). No ROS
import.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.config import RecognizerConfig
from mptf_ros.datasets.rosbag import BagClouds
from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.mapping.pose_graph import PoseGraph
from mptf_ros.mapping.slam_data import Edge, Loop, Session, SlamError, SlamKeyframe, SlamResult, SlamSettings
from mptf_ros.mapping.slam_files import check_output_dir, voxelise, write_results
from mptf_ros.evaluation.trajectory_error import trajectory_metrics
from mptf_ros.poses import invert, pose_from_xyzrpy, relative_in_lidar, rotation_angle
from mptf_ros.sensors.pointcloud import Cloud

__all__ = ["SlamSettings", "SlamResult", "SlamError", "slam"]


class KeyframeEdges:
    """GICP of each new keyframe cloud onto a few earlier keyframes of its session (``gaps``
    keyframes back), started from the odometry: edges that keep the map locally rigid where
    the odometry drifts (KISS-ICP's roll and pitch follow the ground's undulations only in
    part). A registration that ends further from the odometry's guess than the odometry can
    drift (0.5 m + 5 % of the distance, 2 degrees), or does not converge, is dropped."""

    def __init__(self, gaps: Sequence[int], voxel: float, max_correspondence: float = 1.0) -> None:
        self.gaps = tuple(sorted(set(int(g) for g in gaps)))
        self.voxel = float(voxel)
        self.max_correspondence = float(max_correspondence)
        self._window: list[tuple[int, np.ndarray, Any, Any]] = []
        self.rejected = 0

    def reset(self) -> None:
        """A new session: its keyframes are not registered onto the previous one's."""
        self._window = []

    def add(self, key: int, odom: np.ndarray, cloud: np.ndarray) -> list[Edge]:
        import small_gicp

        if not self.gaps:
            return []
        pc, tree = small_gicp.preprocess_points(np.asarray(cloud, dtype=np.float64), downsampling_resolution=self.voxel,
                                                num_neighbors=10, num_threads=1)
        edges = []
        for gap in self.gaps:
            if gap > len(self._window):
                break
            key_j, odom_j, pc_j, tree_j = self._window[-gap]
            guess = invert(odom_j) @ odom
            res = small_gicp.align(pc_j, pc, tree_j, init_T_target_source=guess, registration_type="GICP",
                                   max_correspondence_distance=self.max_correspondence, num_threads=1)
            T = np.asarray(res.T_target_source)
            D = invert(guess) @ T
            if (not res.converged or np.linalg.norm(D[:3, 3]) > 0.5 + 0.05 * np.linalg.norm(guess[:3, 3])
                    or rotation_angle(D) > math.radians(2.0)):
                self.rejected += 1
                continue
            edges.append(Edge(key_j, key, T))
        self._window = (self._window + [(key, odom, pc, tree)])[-self.gaps[-1]:]
        return edges


def _scans_with_times(source: BagClouds) -> Iterator[tuple[Cloud, np.ndarray | None, np.ndarray | None]]:
    """``(cloud, per-point times or None, ground-truth pose or None)`` of a bag, malformed clouds
    counted in ``source.bad`` and skipped (:meth:`BagClouds.messages` plus the per-point times
    that deskewing needs)."""
    from mptf_ros.mapping.odometry import point_times

    for msg, cloud, _, gt in source.messages():
        try:
            times = point_times(msg, source.intensity_field)
        except ValueError as err:
            source.count_malformed(err)
            continue
        yield cloud, times, gt


def slam(
    bags: Sequence[str | Path],
    cfg: RecognizerConfig,
    out_dir: str | Path | None = None,
    settings: SlamSettings | None = None,
    topic: str | None = None,
    odom_topic: str | None = None,
    gt_topic: str | None = None,
    progress: bool = True,
    save_map: str | Path | None = None,
) -> SlamResult:
    """Map ``bags`` (one session each) and write the results folder when ``out_dir`` is given;
    ``save_map``: also a localisation map there (:func:`save_localization_map`)."""
    from mptf_ros.recognizer import PlaceRecognizer

    settings = settings or SlamSettings()
    if not bags:
        raise SlamError("no bag given")
    if out_dir is not None:
        check_output_dir(Path(out_dir))
    if not cfg.verification.icp:
        raise SlamError("mptf slam needs verified loops with a pose: set verification.icp: true")
    if cfg.mode != "mapping":
        raise SlamError(f"mptf slam maps: mode must be mapping, got {cfg.mode!r}")
    if cfg.keyframe_distance == 0:
        cfg = cfg.replace(keyframe_distance=settings.keyframe_distance)
    started = time.perf_counter()
    # every bag is checked (topics, odometry) before the model loads
    sources = [BagClouds(bag, topic, odom_topic or None, gt_topic, cfg.intensity_field or None,
                         cfg.odom_tolerance_s, cfg.lidar_to_base) for bag in bags]
    from mptf_ros.descriptors import check_model_file
    from mptf_ros.sensors.resolve import resolve_sensor

    check_model_file(cfg)
    cfg, detection = resolve_sensor(cfg, sources[0].first_messages())  # sensor: auto -> the preset found
    map_lock = None
    if save_map is not None:  # the map file this run will write: refuse a second writer before the run
        from mptf_ros.database import MapLock

        map_lock = MapLock(save_map).acquire()
    rec = PlaceRecognizer.from_config(cfg)
    sensor = rec.descriptor.sensor
    lidar_to_base = pose_from_xyzrpy(cfg.lidar_to_base)
    sessions: list[Session] = []
    keyframes: dict[int, SlamKeyframe] = {}
    candidates: list[LoopCandidate] = []
    edges: list[Edge] = []
    local = KeyframeEdges(settings.keyframe_edges, settings.map_voxel)
    try:
        for s, (bag, source) in enumerate(zip(bags, sources)):
            local.reset()
            sess = Session(bag=str(bag), odometry_source=f"topic {source.odom_topic}" if source.odom_topic else "kiss-icp")
            sess.counts = dict.fromkeys(("clouds", "no_odometry", "keyframes", "deskewed"), 0)
            sessions.append(sess)
            for cloud, pose, gt in _session_stream(source, sensor, settings, sess, progress, s, len(bags)):
                sess.counts["clouds"] += 1
                if pose is None:
                    sess.counts["no_odometry"] += 1
                    continue
                index = len(sess.stamps)
                sess.stamps.append(cloud.stamp_s)
                sess.odom.append(pose)
                sess.gt.append(gt)
                cands = rec.process(cloud, pose)
                if rec.last_keyframe_id is not None:
                    key = int(rec.last_keyframe_id)
                    r = np.linalg.norm(cloud.xyz, axis=1)
                    near = cloud.xyz[(r >= sensor.min_range) & (r < sensor.max_range)]
                    keyframes[key] = SlamKeyframe(key, s, index, cloud.stamp_s, pose, gt, voxelise(near, settings.map_voxel))
                    edges += local.add(key, pose, keyframes[key].cloud)
                    sess.keyframes.append(key)
                    sess.counts["keyframes"] += 1
                usable = [c for c in cands if c.has_pose][: settings.loops_per_query]
                candidates += usable
            sess.counts["malformed"] = source.bad
        if not keyframes:
            raise SlamError("no keyframe: no cloud with odometry and enough points in " + ", ".join(map(str, bags)))
        loops = [Loop(c, int(c.query_id), int(c.match_id), relative_in_lidar(c.transform(), lidar_to_base))
                 for c in candidates if int(c.query_id) in keyframes and int(c.match_id) in keyframes]
        graph = _optimise(sessions, keyframes, loops, edges, settings)
        optimized = {k: graph.pose(k) for k in graph.keys}
        _grade_loops(graph, keyframes, loops, settings)
        result = SlamResult(sessions, keyframes, loops, edges, optimized, {})
        result.summary = _summary(result, cfg, settings, rec, time.perf_counter() - started)
        if save_map is not None:
            result.summary["saved_map"] = save_localization_map(rec, optimized, save_map)
    finally:
        rec.close()
        if map_lock is not None:
            map_lock.release()
    result.summary["sensor"], result.summary["sensor_detection"] = cfg.sensor, detection
    result.summary["keyframe_edges"] = {"gaps": list(settings.keyframe_edges), "edges": len(edges),
                                        "rejected": local.rejected}
    if out_dir is not None:
        try:
            result.out_dir = write_results(Path(out_dir), result, cfg, settings)
        except OSError as err:  # checked before the run; a disk that fills up meanwhile
            raise SlamError(f"writing the results into {out_dir} failed: {err}") from err
    return result


def save_localization_map(rec: Any, optimized: dict[int, np.ndarray], path: str | Path) -> dict[str, Any]:
    """Write the keyframes ``optimized`` holds (the placed sessions') as a localisation map at
    ``path``: their descriptors and yaw signatures from the recognizer's database, their
    optimised LiDAR poses in the map frame (session 0's odometry frame), their clouds from
    the verifier; clouds first and the map file last, as the node saves (a new map id)."""
    from mptf_ros.database import DescriptorDatabase
    from mptf_ros.verification.cloud_store import MapClouds

    src = rec.database
    keys = [int(k) for k in src.keyframe_ids if int(k) in optimized]
    if not keys:
        raise SlamError("no placed keyframe to save as a map")
    out = DescriptorDatabase(src.dim, "flat", src.exclude_recent_s, src.exclude_recent_frames, src.model_sha256,
                             src.descriptor_name, src.sensor)
    for k in keys:
        out.add(src.descriptor(k), src.stamp(k), keyframe_id=k, pose=optimized[k], signature=src.signature(k))
    out.next_keyframe_id = max(keys) + 1
    binding = rec.verifier.save_map(path, out.map_id, keys)
    out.save(path, overwrite=True, clouds=binding)
    MapClouds.collect_garbage(path, out.map_id, binding)
    return {"path": str(path), "keyframes": len(keys), "clouds": int(binding["keyframes"]), "map_id": out.map_id}


def _session_stream(source: BagClouds, sensor: Any, settings: SlamSettings, sess: Session, progress: bool,
                    s: int, n: int) -> Iterator[tuple[Cloud, np.ndarray | None, np.ndarray | None]]:
    """``(cloud, odometry LiDAR pose or None, ground truth or None)``; with KISS-ICP the cloud
    is the deskewed sweep in the frame of its pose."""
    stream: Any
    if source.odom_topic:
        stream = source
    else:
        from mptf_ros.mapping.odometry import LidarOdometry, OdometryCheck

        odometry = LidarOdometry.for_sensor(sensor, deskew=settings.deskew, max_threads=settings.odometry_threads)
        sess.odometry_check = check = OdometryCheck()

        def kiss() -> Iterator[tuple[Cloud, np.ndarray | None, np.ndarray | None]]:
            for cloud, times, gt in _scans_with_times(source):
                if len(cloud) == 0:
                    yield cloud, None, gt
                    continue
                pose = odometry.register(cloud.xyz, times, cloud.stamp_s)
                check.add(odometry, cloud.stamp_s)
                sess.counts["deskewed"] = odometry.deskewed_frames
                yield Cloud(odometry.deskewed.astype(np.float32), cloud.intensity, cloud.stamp_ns, cloud.frame_id), pose, gt

        stream = kiss()
    if progress:
        from tqdm import tqdm

        desc = "slam" if n == 1 else f"slam {s + 1}/{n}"
        stream = tqdm(stream, total=len(source), unit="cloud", desc=desc, dynamic_ncols=True)
    yield from stream


def _optimise(sessions: list[Session], keyframes: dict[int, SlamKeyframe], loops: list[Loop], edges: list[Edge],
              settings: SlamSettings) -> PoseGraph:
    """Batch pose graph: session 0, then every further session placed by its loops; odometry
    chains, keyframe GICP edges and robust loops."""
    graph = PoseGraph(odometry_sigmas=settings.odometry_sigmas, loop_sigmas=settings.loop_sigmas,
                      robust=settings.robust, robust_param=settings.robust_param, incremental=False)
    session_of = {k: kf.session for k, kf in keyframes.items()}
    for s, sess in enumerate(sessions):
        if not sess.keyframes:
            continue
        start = None
        if len(graph):
            placed = {k for k in graph.keys}
            into = [lp for lp in loops if session_of[lp.key_query] == s and lp.key_match in placed]
            into += [_reversed(lp) for lp in loops if session_of[lp.key_match] == s and lp.key_query in placed]
            offset, support = _session_offset(graph, keyframes, into, settings.session_loops)
            sess.placement = {"loops_into_placed_sessions": len(into), "agreeing": support}
            if offset is None:
                continue
            start = offset @ keyframes[sess.keyframes[0]].odom
        for i, key in enumerate(sess.keyframes):
            graph.add_odometry(key, keyframes[key].odom, new_chain_at=start if i == 0 else None)
        for e in edges:
            if session_of[e.key_to] == s:
                graph.add_edge(e.key_from, e.key_to, e.T, settings.edge_sigmas)
        sess.placed = True
        for lp in loops:
            if lp.key_query in graph and lp.key_match in graph and (
                    session_of[lp.key_query] == s or session_of[lp.key_match] == s):
                graph.add_loop(lp.key_query, lp.key_match, lp.T)
        graph.optimize()
    return graph


def _reversed(lp: Loop) -> Loop:
    return Loop(lp.candidate, lp.key_match, lp.key_query, invert(lp.T))


def _session_offset(graph: PoseGraph, keyframes: dict[int, SlamKeyframe], into: list[Loop],
                    needed: int) -> tuple[np.ndarray | None, int]:
    """The map-from-odometry offset of a session that most of its loops into placed keyframes
    agree on (within 3 m and 3 degrees), or None when fewer than ``needed`` agree."""
    if not into:
        return None, 0
    proposals = [graph.pose(lp.key_match) @ lp.T @ invert(keyframes[lp.key_query].odom) for lp in into]
    support = []
    for A in proposals:
        n = 0
        for B in proposals:
            D = invert(A) @ B
            n += float(np.linalg.norm(A[:3, 3] - B[:3, 3])) < 3.0 and rotation_angle(D) < math.radians(3.0)
        support.append(n)
    best = int(np.argmax(support))
    if support[best] < needed:
        return None, int(support[best])
    return proposals[best], int(support[best])


def _grade_loops(graph: PoseGraph, keyframes: dict[int, SlamKeyframe], loops: list[Loop], settings: SlamSettings) -> None:
    errors = {(f.key_query, f.key_match): (m, r) for f, m, r in graph.loop_errors()}
    for lp in loops:
        if (lp.key_query, lp.key_match) in errors:
            lp.residual_m, lp.residual_rad = errors[(lp.key_query, lp.key_match)]
            lp.kept = lp.residual_m < settings.kept_residual_m
        a, b = keyframes[lp.key_query].gt, keyframes[lp.key_match].gt
        if a is not None and b is not None:
            lp.gt_distance_m = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


# --------------------------------------------------------------------------- evaluation


def _evaluation(result: SlamResult) -> dict[str, Any] | None:
    per_session = []
    joint_est: list[np.ndarray] = []
    joint_ref: list[np.ndarray] = []
    for s, sess in enumerate(result.sessions):
        rows = [i for i, g in enumerate(sess.gt) if g is not None]
        if len(rows) < 3:
            per_session.append(None)
            continue
        ref = [sess.gt[i] for i in rows]
        entry: dict[str, Any] = {"odometry": trajectory_metrics([sess.odom[i] for i in rows], ref)}
        opt = result.optimized_trajectory(s)
        if opt is not None:
            entry["optimized"] = trajectory_metrics([opt[i] for i in rows], ref)
            joint_est += [opt[i] for i in rows]
            joint_ref += ref
        per_session.append(entry)
    if not any(per_session):
        return None
    out: dict[str, Any] = {"metric": "evo APE translation RMSE after SE(3) alignment; RPE translation RMSE over 10 m"}
    if len(result.sessions) == 1:
        out.update(per_session[0])
        odo, opt = out["odometry"]["ape_rmse_m"], out.get("optimized", {}).get("ape_rmse_m")
    else:
        out["sessions"] = per_session
        out["optimized_all_sessions"] = trajectory_metrics(joint_est, joint_ref) if joint_est else None
        odo = float(np.sqrt(np.mean([e["odometry"]["ape_rmse_m"] ** 2 for e in per_session if e])))
        opt = out["optimized_all_sessions"]["ape_rmse_m"] if joint_est else None
        out["odometry_rms_of_sessions_ape_rmse_m"] = odo
    out["ape_ratio_odometry_over_optimized"] = odo / opt if opt else None
    return out


def _summary(result: SlamResult, cfg: RecognizerConfig, settings: SlamSettings, rec: Any, seconds: float) -> dict[str, Any]:
    loops = result.loops
    graded = [lp for lp in loops if not math.isnan(lp.gt_distance_m)]
    kept = [lp for lp in loops if lp.kept]
    summary: dict[str, Any] = {
        "bags": [s.bag for s in result.sessions],
        "descriptor": rec.descriptor.name,
        "sessions": [
            {"bag": s.bag, "odometry": s.odometry_source, **s.counts, "placed": s.placed,
             **({"placement": s.placement} if s.placement else {}),
             "odometry_check": s.odometry_check.summary() if s.odometry_check is not None else None}
            for s in result.sessions
        ],
        # One line per session whose odometry cannot be trusted (the run goes on: the map is
        # still written, but its poses are suspect).
        "odometry_warnings": [f"session {k} ({s.bag}): {s.odometry_check.warning()}" for k, s in enumerate(result.sessions)
                              if s.odometry_check is not None and s.odometry_check.warning()],
        "keyframes": len(result.keyframes),
        "keyframe_distance_m": cfg.keyframe_distance,
        "recognizer": {k: v for k, v in rec.stats.to_dict().items() if k != "last_ms"},
        "loops": {
            "verified_candidates_used": len(loops),
            "kept_by_robust_kernel": len(kept),
            "overruled": sum(1 for lp in loops if not lp.kept and not math.isnan(lp.residual_m)),
            "not_in_graph": sum(1 for lp in loops if math.isnan(lp.residual_m)),
            "kept_residual_m": settings.kept_residual_m,
        },
        "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(settings).items()},
        "seconds": round(seconds, 2),
    }
    if graded:
        false_kept = [lp for lp in kept if lp.gt_distance_m > settings.radius]
        summary["loops"].update({
            "radius_m": settings.radius,
            "true_candidates": sum(lp.gt_distance_m <= settings.radius for lp in graded),
            "false_candidates": sum(lp.gt_distance_m > settings.radius for lp in graded),
            "false_kept": len(false_kept),
            "kept_gt_distance_max_m": max((lp.gt_distance_m for lp in kept), default=None),
        })
    summary["evaluation"] = _evaluation(result)
    return summary
