"""The ``place_recognizer`` node: PointCloud2 in, loop candidates out.

A thin rclpy shell around :class:`mptf_ros.live.LivePipeline`, which runs the same
:class:`~mptf_ros.recognizer.PlaceRecognizer` that ``mptf replay`` drives: the subscription
callback hands each cloud to the pipeline's one-slot buffer (the newest wins, a replaced one
is counted as dropped), a describe thread runs the critical path (decode, gate, descriptor,
query, insert) and a verify thread checks the candidates off it and publishes them in
keyframe order. Parameters are the fields of ``mptf_ros.config.RecognizerConfig`` with the
same names (``config/place_recognizer.yaml``).

The sensor is settled before the pipeline starts, as replay settles it: the first cloud is
checked against the configured preset (or, for ``sensor: auto``, tells it). The recognizer is
built at start, so a missing or broken model or map stops the node at once, unless what it
is built from depends on the sensor (``sensor: auto`` choosing among several shipped models):
then it is built once, after the first cloud.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from typing import Any

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from mptf_ros.config import (
    RecognizerConfig,
    config_from_dict,
    flatten,
    mode_defaults,
    mode_dependent,
    parameter_help,
    unknown_parameters,
)
from mptf_ros.descriptors import needs_sensor
from mptf_ros.live import LivePipeline, PipelineCounters, run_counters
from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.map_pose import best_map_pose
from mptf_ros.poses import PoseBuffer, pose_from_xyzrpy, pose_of_msg, stamp_ns
from mptf_ros.recognizer import Keyframe, PlaceRecognizer, RecognizerStats
from mptf_ros.ros import conversions as conv
from mptf_ros.sensors import detect as sensor_detect
from mptf_ros.sensors.pointcloud import Cloud, cloud_from_msg
from mptf_ros.sensors.resolve import SensorError, resolve_sensor
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.verification import VerificationError

__all__ = ["PlaceRecognizerNode", "main", "OUTPUT_QOS"]

#: Outputs: reliable, keep-last 100.
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
#: Loops drawn in /mptf/loop_markers (the newest).
MAX_MARKER_LOOPS = 5000
#: Odometry: best effort accepts both reliable and best-effort publishers.
ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
#: A problem counter that grew within this many seconds turns /diagnostics to WARN.
WARN_WINDOW_S = 10.0


class PlaceRecognizerNode(Node):
    """Loop-closure detection node; see the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("place_recognizer", **kwargs)
        self.cfg = self._read_parameters()
        self._warn_unknown_parameters()
        self.recognizer: PlaceRecognizer | None = None
        if not needs_sensor(self.cfg):
            self.recognizer = self._build(self.cfg)
        sensor_detect.preload()  # the first cloud's sensor check must not wait for imports
        self.lidar_to_base = pose_from_xyzrpy(self.cfg.lidar_to_base)
        self.counters = {"odom_refused": 0, "initial_pose_refused": 0, "no_pose": 0, "published": 0, "map_poses": 0, "saves": 0, "save_failures": 0}
        self._odom_lock = threading.Lock()
        self._db_lock = threading.Lock()
        self._poses = PoseBuffer(self.cfg.odom_tolerance_s)
        self._odom_frame = "odom"
        self._marker_pairs: list[tuple[np.ndarray, np.ndarray]] = []
        self._last_warning = ""
        self._save_error: str | None = None  # the last save's failure, until a save succeeds
        self._problems: dict[str, int] = {}
        self._problem_seen: dict[str, float] = {}
        self._stopping = threading.Event()
        self._saving = False  # a save is draining the verify queue: no periodic save inside it
        self._inserted = 0
        self._fatal: str | None = None

        self.pub = self.create_publisher(Float64MultiArray, self.cfg.candidates_topic, OUTPUT_QOS)
        self.pub_lio = (self.create_publisher(Float64MultiArray, "lio_loop/loop_closure_detection", OUTPUT_QOS)
                        if self.cfg.lio_sam_compat else None)
        self.pub_markers = None
        if self.cfg.publish_markers and self.cfg.odom_topic:
            from visualization_msgs.msg import MarkerArray

            self.pub_markers = self.create_publisher(MarkerArray, self.cfg.markers_topic, OUTPUT_QOS)
        self.pub_map_pose = None
        if self.cfg.mode == "localization":
            from geometry_msgs.msg import PoseWithCovarianceStamped

            self.pub_map_pose = self.create_publisher(PoseWithCovarianceStamped, self.cfg.map_pose_topic, OUTPUT_QOS)
        self.pub_diag = None
        if self.cfg.publish_diagnostics:
            from diagnostic_msgs.msg import DiagnosticArray

            self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", OUTPUT_QOS)
            self.create_timer(self.cfg.diagnostics_period_s, self._publish_diagnostics)
        self.pipeline: LivePipeline | None = None  # started by the first cloud, once the sensor is settled
        self.create_subscription(PointCloud2, self.cfg.cloud_topic, self._on_cloud, qos_profile_sensor_data)
        if self.cfg.odom_topic:
            self.create_subscription(Odometry, self.cfg.odom_topic, self._on_odom, ODOM_QOS)
        self._initial_pose: tuple[np.ndarray, float] | None = None  # told before the recognizer was built
        if self.cfg.initial_pose_topic and self.cfg.mode == "localization":
            from geometry_msgs.msg import PoseWithCovarianceStamped

            self.create_subscription(PoseWithCovarianceStamped, self.cfg.initial_pose_topic, self._on_initial_pose,
                                     OUTPUT_QOS)
        self.create_service(Trigger, "~/save_database", self._on_save)
        self.add_on_set_parameters_callback(self._refuse_changes)
        if self.recognizer is None:
            self.get_logger().info(f"listening on {self.cfg.cloud_topic}; the first cloud tells the sensor, "
                                   "then the recognizer is built")
        else:
            self._log_ready()

    def _build(self, cfg: RecognizerConfig) -> PlaceRecognizer:
        return PlaceRecognizer.from_config(cfg, log=self.get_logger().info, verifier_process=True,
                                           warn=self.get_logger().warning)

    def _log_ready(self) -> None:
        rec = self.recognizer
        db = rec.database
        self.get_logger().info(
            f"{rec.descriptor.name} descriptor, sensor {self.cfg.sensor}, mode {self.cfg.mode}, "
            f"threshold {rec.distance_threshold:g}; database {self.cfg.database_path or '(in memory)'} "
            f"with {len(db)} keyframes, next id {db.next_keyframe_id}; listening on {self.cfg.cloud_topic}"
        )

    # -- parameters ---------------------------------------------------------------------

    def _read_parameters(self) -> RecognizerConfig:
        """Every parameter of the schema; ``mode`` first, so that the others are declared with
        the defaults of that mode (a parameter given explicitly wins, as any ROS override)."""
        helps = parameter_help()
        by_mode = mode_dependent()
        mode = self.declare_parameter("mode", RecognizerConfig().mode, ParameterDescriptor(description=helps["mode"])).value
        defaults = mode_defaults(mode) if isinstance(mode, str) else {}
        values: dict[str, Any] = {"mode": mode}
        for name, default in flatten(RecognizerConfig()).items():
            if name == "mode":
                continue
            # doubles accept integers on the command line (-p exclude_recent_s:=30)
            dynamic = isinstance(default, (float, list))
            text = helps[name] + ("".join(f"; default in {m} mode: {v}" for m, v in by_mode[name].items())
                                  if name in by_mode else "")
            desc = ParameterDescriptor(description=text, dynamic_typing=dynamic)
            values[name] = self.declare_parameter(name, defaults.get(name, default), desc).value
        return config_from_dict(values)

    def _warn_unknown_parameters(self) -> None:
        """ROS keeps parameters given for names the node never declares: name them once."""
        given = set(getattr(self, "_parameter_overrides", {}))
        unknown = unknown_parameters(given)
        if unknown:
            self.get_logger().warning(f"ignoring unknown parameters {', '.join(unknown)} (not parameters of "
                                      "place_recognizer: see config/place_recognizer.yaml)")

    def _refuse_changes(self, params: list[Any]) -> SetParametersResult:
        return SetParametersResult(successful=False, reason="parameters are read at start: restart the node to change them")

    # -- inputs -------------------------------------------------------------------------

    def _on_cloud(self, msg: PointCloud2) -> None:
        if self.pipeline is not None:
            self.pipeline.submit(msg)
        elif self._fatal is None and not self._stopping.is_set():
            self._start(msg)

    def _start(self, msg: PointCloud2) -> None:
        """The first cloud: settle the sensor (detect it for ``sensor: auto``, or check the
        configured preset against it), build the recognizer if it waited for that, and start
        the pipeline with this cloud. Clouds that fit no preset, or not the configured one,
        stop the node with one line (exit status 1)."""
        try:
            cfg, note = resolve_sensor(self.cfg, [msg])
            self.get_logger().info(note)
            if self.recognizer is None:
                self.recognizer = self._build(cfg)
                self._log_ready()
            elif cfg.sensor != self.cfg.sensor:  # built at start for sensor: auto; now the clouds told it
                self.recognizer.use_sensor(SensorConfig.preset(cfg.sensor), self.get_logger().info)
        except (SensorError, ValueError, OSError) as err:
            self._fatal = str(err)
            self.get_logger().error(self._fatal)
            rclpy.try_shutdown()  # spin returns; main exits with status 1
            return
        self.cfg = cfg
        if self._initial_pose is not None:
            self._seed(*self._initial_pose)
        v = cfg.verification
        self.pipeline = LivePipeline(self.recognizer, self._load, self._on_keyframe, queue_size=v.queue_size,
                                     on_overflow=v.on_overflow, warn=self._warn, lock=self._db_lock).start()
        self.pipeline.submit(msg)

    def _load(self, msg: PointCloud2) -> tuple[Cloud, np.ndarray | None, None]:
        """Decode a cloud and find its pose (the pipeline's describe thread)."""
        cloud = cloud_from_msg(msg, self.cfg.intensity_field or None)
        pose = self._pose_for(cloud.stamp_s) if self.cfg.odom_topic else None
        return cloud, pose, None

    def _on_odom(self, msg: Odometry) -> None:
        try:
            pose = pose_of_msg(msg) @ self.lidar_to_base
        except ValueError as err:  # a quaternion without a direction
            pose, reason = None, str(err)
        else:
            reason = "pose contains NaN or inf"
        if pose is None or not np.all(np.isfinite(pose)):
            self.counters["odom_refused"] += 1
            self._warn(f"refusing an odometry message at {stamp_ns(msg.header) * 1e-9:.3f} s: {reason}")
            return
        self._odom_frame = msg.header.frame_id or self._odom_frame
        with self._odom_lock:
            self._poses.add(stamp_ns(msg.header) * 1e-9, pose)

    def _on_initial_pose(self, msg: Any) -> None:
        """Where the robot is in the map (``initial_pose_topic``): tracking starts from it."""
        frame = msg.header.frame_id
        try:
            pose = pose_of_msg(msg)
            why = "it contains NaN or inf" if not np.all(np.isfinite(pose)) else None
        except ValueError as err:  # a quaternion without a direction
            why = str(err)
        if why is None and frame and frame != self.cfg.map_frame:
            why = f"it is in frame {frame!r}, not map_frame {self.cfg.map_frame!r}"
        if why is not None:
            self.counters["initial_pose_refused"] += 1
            self._warn(f"refusing an initial pose: {why}")
            return
        stamp = stamp_ns(msg.header) * 1e-9
        if self.recognizer is None or self.pipeline is None:
            self._initial_pose = (pose, stamp)  # used once the first cloud has built the recognizer
            return
        self._seed(pose, stamp)

    def _seed(self, pose: np.ndarray, stamp: float) -> None:
        odom = None
        if self.cfg.odom_topic:
            with self._odom_lock:  # a pose stamped 0 (some tools): the newest odometry
                at = stamp if stamp > 0 else self._poses.newest_stamp
                odom = None if at is None else self._poses.lookup(at)
        self.recognizer.seed_pose(pose, stamp, odom)
        x, y = pose[0, 3], pose[1, 3]
        self.get_logger().info(f"initial pose x {x:.2f} y {y:.2f} m in {self.cfg.map_frame}: tracking starts from it"
                               + ("" if odom is not None or not self.cfg.odom_topic else " (no odometry at its stamp)"))

    def _pose_for(self, stamp: float) -> np.ndarray | None:
        """The odometry pose at ``stamp``, waiting briefly for odometry that lags the cloud."""
        deadline = time.monotonic() + 2 * self.cfg.odom_tolerance_s + 0.05
        while True:
            with self._odom_lock:
                pose = self._poses.lookup(stamp)
                newest = self._poses.newest_stamp
            if pose is not None and (newest is not None and newest >= stamp):
                return pose
            if time.monotonic() > deadline or self._stopping.is_set():
                if pose is None:
                    self.counters["no_pose"] += 1
                    self._warn(f"no odometry within {self.cfg.odom_tolerance_s} s of the cloud at {stamp:.3f} s")
                return pose
            time.sleep(0.005)

    # -- outputs ------------------------------------------------------------------------

    def _on_keyframe(self, keyframe: Keyframe, cands: list[LoopCandidate], verified: bool, extra: object) -> None:
        """Publish a keyframe's candidates (the pipeline's verify thread, in keyframe order)."""
        if cands:
            try:
                self.pub.publish(conv.candidates_msg(cands))
                self.counters["published"] += 1
                if self.pub_lio is not None:
                    self.pub_lio.publish(conv.lio_sam_msg(cands[0]))
                if self.pub_markers is not None and keyframe.pose is not None:
                    self._publish_markers(keyframe, cands)
                if self.pub_map_pose is not None:
                    found = best_map_pose(keyframe, cands, self.lidar_to_base)
                    if found is not None:
                        self.pub_map_pose.publish(conv.map_pose_msg(found.pose, found.covariance, self.cfg.map_frame,
                                                                    keyframe.cloud.stamp_ns))
                        self.counters["map_poses"] += 1
            except Exception as err:  # noqa: BLE001 - publishers are gone while shutting down
                if not self._stopping.is_set():
                    raise
                self.get_logger().debug(f"not published while shutting down: {err}")
        if keyframe.inserted:
            self._inserted += 1  # counted here, in keyframe order: the describe thread runs ahead
            n = self.cfg.save_every_n_keyframes
            if self.cfg.database_path and n > 0 and self._inserted % n == 0 and not self._saving:
                self._try_save("periodic save", drain_here=True)

    def _publish_markers(self, keyframe: Keyframe, cands: list[LoopCandidate]) -> None:
        by_id = {int(m.keyframe_id): m for m, _, _ in keyframe.matches}
        for c in cands:
            match = by_id.get(int(c.match_id))
            if match is not None and match.pose is not None:
                self._marker_pairs.append((keyframe.pose[:3, 3].copy(), np.asarray(match.pose)[:3, 3].copy()))
        del self._marker_pairs[:-MAX_MARKER_LOOPS]  # bounded on a long run
        self.pub_markers.publish(conv.markers_msg(self._marker_pairs, self._odom_frame, keyframe.cloud.stamp_ns, 0))

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if not self.cfg.database_path:
            response.success, response.message = False, "database_path is empty: the database lives in memory only"
            return response
        if self.recognizer is None:
            response.success, response.message = False, "no cloud yet: the recognizer waits for the first cloud"
            return response
        if self.cfg.mode != "mapping":
            response.success, response.message = False, "localization mode does not change the map: nothing to save"
            return response
        error = self._try_save("save on request")
        if error is not None:
            response.success, response.message = False, error
            return response
        response.success, response.message = True, f"saved {len(self.recognizer.database)} keyframes to {self.cfg.database_path}"
        return response

    def save_database(self, drain_here: bool = False) -> int | None:
        """Save the map now, complete: every keyframe in the database with its cloud. The
        describe thread is held off (``_db_lock``) while the keyframes it already inserted are
        verified: in this thread with ``drain_here`` (the verify thread's periodic save, or the
        final save once the pipeline stopped), else by the verify thread while this one waits.
        Returns the keyframes saved, or None when another save already running covers this one.
        Raises on failure."""
        while not self._db_lock.acquire(timeout=0.05):
            if drain_here and self._saving:
                return None  # a save from another thread waits for this thread: it covers ours
        try:
            self._saving = True
            if self.pipeline is not None:
                if drain_here:
                    self.pipeline.drain_waiting()
                elif not self.pipeline.wait_verified(60.0):
                    raise TimeoutError("the keyframes waiting for verification were not handled within 60 s")
            self.recognizer.save_database(self.cfg.database_path)
            n = len(self.recognizer.database)
        finally:
            self._saving = False
            self._db_lock.release()
        self.counters["saves"] += 1
        self._save_error = None
        return n

    def _try_save(self, what: str, drain_here: bool = False) -> str | None:
        """Save, and on failure count it, keep /diagnostics at WARN and return the reason."""
        try:
            self.save_database(drain_here)
        except Exception as err:  # noqa: BLE001 - any failure of a save: counted, said, the node goes on
            self.counters["save_failures"] += 1
            self._save_error = f"{what} of {self.cfg.database_path} failed: {err}"
            self._warn(self._save_error)
            return self._save_error
        return None

    def _warn(self, text: str) -> None:
        self._last_warning = text
        self.get_logger().warning(text, throttle_duration_sec=self.cfg.log_throttle_s)

    def _diagnostics_values(self) -> dict[str, object]:
        rec, pipeline = self.recognizer, self.pipeline
        values: dict[str, object] = run_counters(rec.stats if rec is not None else RecognizerStats(),
                                                 pipeline.counters if pipeline is not None else PipelineCounters())
        values.update(self.counters)
        values["ready"] = int(pipeline is not None)  # 0 until the first cloud has settled the sensor
        values["verification_queue"] = pipeline.queue_length if pipeline is not None else 0
        values["database_size"] = len(rec.database) if rec is not None else 0
        values["descriptor"] = rec.descriptor.name if rec is not None else self.cfg.descriptor
        verifier = rec.verifier if rec is not None else None
        if verifier is not None:
            try:
                stats = verifier.stats()
            except VerificationError:
                stats = {}
            for key in ("clouds_evicted", "prepared_misses"):
                if key in stats:
                    values[key] = stats[key]
        values["verification_restarts"] = int(getattr(verifier, "restarts", 0))
        for key in ("latency_ms_median", "latency_ms_p95"):
            values[key] = math.nan if values.get(key) is None else float(values[key])  # type: ignore[arg-type]
        for step, ms in (rec.stats.last_ms.items() if rec is not None else ()):
            values[f"last_{step}_ms"] = float(ms)
        return values

    def _warning(self, values: dict[str, object]) -> str | None:
        """The WARN message of /diagnostics, or None (OK): a failed last save, or a problem
        counter that grew in the last ``WARN_WINDOW_S`` seconds."""
        if self._save_error is not None:
            return self._save_error
        failure = self.recognizer.verification_failure if self.recognizer is not None else None
        if failure is not None:  # sticky: no check can run any more
            return f"verification unavailable, candidates go out unverified: {failure}"
        now = time.monotonic()
        for key in ("malformed", "failed", "skipped_sparse", "skipped_degenerate", "odom_refused", "initial_pose_refused",
                    "no_pose", "dropped", "verification_dropped", "published_unverified", "verification_restarts"):
            if int(values[key]) > self._problems.get(key, 0):  # type: ignore[call-overload]
                self._problems[key] = int(values[key])  # type: ignore[call-overload]
                self._problem_seen[key] = now
        recent = [k for k, t in self._problem_seen.items() if now - t <= WARN_WINDOW_S]
        if not recent:
            return None
        return self._last_warning or f"{', '.join(sorted(recent))} in the last {WARN_WINDOW_S:g} s"

    def _publish_diagnostics(self) -> None:
        values = self._diagnostics_values()
        warn = self._warning(values)
        self.pub_diag.publish(conv.diagnostics_msg("mptf_ros: place_recognizer", values, warn, self.get_clock().now().nanoseconds))

    # -- shutdown -----------------------------------------------------------------------

    def shutdown(self) -> bool:
        """Stop the pipeline (after the cloud in hand and the waiting keyframes) and save the
        database; returns False when the final save failed."""
        self._stopping.set()
        ok = True
        try:
            if self.pipeline is not None:
                self.pipeline.stop(drain=True, timeout=30.0)
        except Exception as err:  # noqa: BLE001 - still save what was described
            print(f"place_recognizer: stopping the pipeline failed: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
            ok = False
        if self.recognizer is None:
            return ok
        try:
            if self.cfg.database_path and self.cfg.mode == "mapping":
                n = self.save_database(drain_here=True)  # the pipeline's threads have stopped
                print(f"place_recognizer: saved {n} keyframes to {self.cfg.database_path}", flush=True)
        except Exception as err:  # noqa: BLE001 - any failure of the final save: one line, exit status 1
            print(f"place_recognizer: saving {self.cfg.database_path} failed: {type(err).__name__}: {err}",
                  file=sys.stderr, flush=True)
            ok = False
        finally:
            try:
                self.recognizer.close()
            except Exception as err:  # noqa: BLE001 - the map is saved or said not to be; report and go
                print(f"place_recognizer: closing the verifier failed: {err}", file=sys.stderr, flush=True)
        return ok


def main(args: list[str] | None = None) -> None:
    rclpy.init(args=args)
    try:
        node = PlaceRecognizerNode()
    except (ValueError, OSError, rclpy.exceptions.InvalidParameterTypeException) as err:
        # missing/broken model, bad parameter, refused database: one line, exit status 1
        print(f"place_recognizer: {err}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        raise SystemExit(1) from None
    saved, failed = True, None
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as err:  # noqa: BLE001 - a callback failed: save what there is, then exit 1
        failed = f"{type(err).__name__}: {err}"
    finally:
        # More Ctrl-Cs (a user pressing on, a process group signalled again) must not
        # interrupt the final save, nor reach rclpy's handler once its context is gone.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        saved = node.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if failed is not None:
        print(f"place_recognizer: {failed}", file=sys.stderr, flush=True)
        raise SystemExit(1)
    if node._fatal is not None:
        print(f"place_recognizer: {node._fatal}", file=sys.stderr, flush=True)
        raise SystemExit(1)
    if not saved:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
