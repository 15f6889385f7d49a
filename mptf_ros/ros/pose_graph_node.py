"""The ``pose_graph`` node: odometry + ``/mptf/loop_candidates`` in, an optimised path out.

A thin rclpy shell around ``mptf_ros.mapping.loop_closure_graph.LoopClosureGraph`` (the same core that offline
replay uses): odometry messages become keyframes by travelled distance, candidates are matched
to keyframes by stamp and added as robust loop factors, iSAM2 optimises incrementally, and the
keyframe trajectory is published as ``nav_msgs/Path`` with the loops as a
``visualization_msgs/MarkerArray``.

As a loop-closure back end for any odometry (KISS-ICP, FAST-LIO, wheel odometry, ...): every
odometry message is answered with the map-to-odom correction of the newest keyframe
(``geometry_msgs/TransformStamped`` on ``/mptf/map_to_odom``, and on TF where ``tf2_ros`` is
importable) and the corrected ``nav_msgs/Odometry`` on ``/mptf/odometry``. The optimised
keyframe centres go out as a latched ``PointCloud2`` (``/mptf/map``) and into a PLY file on
the ``~/save_map`` service.

Its parameters are :class:`mptf_ros.config.PoseGraphConfig` (``config/pose_graph.yaml``,
``launch/pose_graph.launch.py``): a bad value stops the node with one line and exit status 1,
a parameter it does not know is named in one warning, and parameters are read at start.

No message stops it: what the core cannot use is skipped and counted (``LoopClosureGraph``:
non-finite or absurd poses, too many loops a second, loops the graph contradicts, solves
that fail and are rolled back), an error in a callback is counted (``failed``) and logged,
and the counters go out on ``/diagnostics`` (WARN while one grew in the last 10 s). The
trajectory file (``trajectory_path``) is written at shutdown whatever came before (Ctrl-C,
SIGTERM, an error); the exit status is 0 unless that write fails.
"""

from __future__ import annotations

import math
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import Point, PoseStamped, TransformStamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import ColorRGBA, Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from mptf_ros.config import PoseGraphConfig, config_from_dict, flatten, parameter_help, unknown_parameters
from mptf_ros.loop_candidates import decode
from mptf_ros.mapping.loop_closure_graph import SKIP_REASONS, LoopClosureGraph
from mptf_ros.mapping.pose_graph import PoseGraph
from mptf_ros.poses import pose_from_xyzquat, quat_from_matrix, stamp_ns
from mptf_ros.ros.conversions import cloud_to_msg, diagnostics_msg, odometry_msg

#: A problem counter that grew within this many seconds turns /diagnostics to WARN.
WARN_WINDOW_S = 10.0
#: The counters that say something was skipped or went wrong (the rest count what went in).
PROBLEMS = ("odometry_refused", "out_of_order", *SKIP_REASONS, "optimisation_failures", "rolled_back",
            "malformed_messages", "failed")


def _to_stamp(msg_stamp: Any, seconds: float) -> None:
    sec = math.floor(seconds)
    msg_stamp.sec = int(sec)
    msg_stamp.nanosec = min(int(round((seconds - sec) * 1e9)), 999_999_999)


class PoseGraphNode(Node):
    """Subscribes odometry and loop candidates, publishes the optimised path and loop markers."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("pose_graph", **kwargs)
        self.cfg = cfg = self._read_parameters()
        self._warn_unknown_parameters()
        graph = PoseGraph(
            odometry_sigmas=tuple(cfg.odometry_sigmas),
            loop_sigmas=tuple(cfg.loop_sigmas),
            robust=cfg.robust_kernel,
            robust_param=cfg.robust_param,
            incremental=True,
        )
        self.driver = LoopClosureGraph(
            graph=graph,
            keyframe_distance=cfg.keyframe_distance,
            keyframe_angle=cfg.keyframe_angle,
            min_fitness=cfg.min_fitness,
            max_loops_per_query=cfg.max_loops_per_query,
            max_loop_translation=cfg.max_loop_translation,
            loop_gate_chi2=cfg.loop_gate_chi2,
            max_loops_per_second=cfg.max_loops_per_second,
        )
        self.frame_id = cfg.frame_id or cfg.map_frame
        self.publish_every = cfg.publish_every_n_keyframes
        self.trajectory_path = cfg.trajectory_path
        self._loops_optimised = 0
        self.node_counts = {"malformed_messages": 0, "failed": 0}
        self._problems_logged = 0
        self._problem_seen: dict[str, tuple[int, float]] = {}
        self._last_problem = ""

        latched = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1,
            reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        # A deep queue: odometry keeps arriving while iSAM2 relinearises after a loop.
        odom_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        candidates_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.path_pub = self.create_publisher(Path, cfg.path_topic, latched)
        self.markers_pub = self.create_publisher(MarkerArray, cfg.markers_topic, latched)
        self.map_pub = self.create_publisher(PointCloud2, cfg.map_topic, latched)
        # Outputs at the odometry's rate: reliable, a short queue, as the odometry itself.
        per_message = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.map_to_odom_pub = self.create_publisher(TransformStamped, cfg.map_to_odom_topic, per_message)
        self.corrected_pub = self.create_publisher(Odometry, cfg.corrected_odom_topic, per_message)
        self.map_frame = cfg.map_frame
        self.map_path = cfg.map_path
        self.tf_broadcaster = _tf_broadcaster(self) if cfg.publish_tf else None
        self.create_service(Trigger, "~/save_map", self.on_save_map)
        self.create_subscription(Odometry, cfg.odom_topic, self._guard(self.on_odometry), odom_qos)
        self.create_subscription(Float64MultiArray, cfg.candidates_topic, self._guard(self.on_candidates),
                                 candidates_qos)
        self.diagnostics_pub = None
        if cfg.publish_diagnostics:
            from diagnostic_msgs.msg import DiagnosticArray

            self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", per_message)
            self.create_timer(cfg.diagnostics_period_s, self._guard(self.publish_diagnostics))
        self.add_on_set_parameters_callback(self._refuse_changes)
        self.get_logger().info(
            f"pose_graph: odometry {cfg.odom_topic}, candidates {cfg.candidates_topic} -> {cfg.path_topic} "
            f"(iSAM2, {cfg.robust_kernel} loop kernel, min_fitness {cfg.min_fitness})"
        )

    # -- parameters ------------------------------------------------------------------------

    def _read_parameters(self) -> PoseGraphConfig:
        """Declare every :class:`PoseGraphConfig` setting and check the values through it."""
        helps = parameter_help(PoseGraphConfig)
        values = {}
        for name, default in flatten(PoseGraphConfig()).items():
            # doubles accept integers on the command line (-p keyframe_distance:=2)
            desc = ParameterDescriptor(description=helps[name], dynamic_typing=isinstance(default, (float, list)))
            values[name] = self.declare_parameter(name, default, desc).value
        return config_from_dict(values, PoseGraphConfig)

    def _warn_unknown_parameters(self) -> None:
        """ROS keeps parameters given for names the node never declares: name them once."""
        unknown = unknown_parameters(getattr(self, "_parameter_overrides", {}), PoseGraphConfig)
        if unknown:
            self.get_logger().warning(f"ignoring unknown parameters {', '.join(unknown)} (not parameters of "
                                      "pose_graph: see config/pose_graph.yaml)")

    def _refuse_changes(self, params: list[Any]) -> SetParametersResult:
        return SetParametersResult(successful=False, reason="parameters are read at start: restart the node to change them")

    # -- callbacks -------------------------------------------------------------------------

    def _guard(self, callback: Callable[..., None]) -> Callable[..., None]:
        """``callback`` as the executor calls it: an error is counted (``failed``) and logged
        with its traceback (throttled), never raised into ``rclpy.spin``; skips it caused are
        logged (throttled)."""

        def guarded(*args: Any) -> None:
            try:
                callback(*args)
            except Exception as err:  # noqa: BLE001 - a node that survives any message
                self.node_counts["failed"] += 1
                self._last_problem = f"{callback.__name__} failed: {err!r}"
                self.get_logger().error(f"{self._last_problem}\n{traceback.format_exc()}",
                                        throttle_duration_sec=self.cfg.log_throttle_s)
            self._log_skips()

        return guarded

    def _log_skips(self) -> None:
        skipped = sum(self.driver.counts[k] for k in PROBLEMS if k in self.driver.counts)
        if skipped > self._problems_logged:
            self._problems_logged = skipped
            self._last_problem = self.driver.last_skip
            self.get_logger().warning(self.driver.last_skip, throttle_duration_sec=self.cfg.log_throttle_s)

    def on_odometry(self, msg: Odometry) -> None:
        pos, q = msg.pose.pose.position, msg.pose.pose.orientation
        values = (pos.x, pos.y, pos.z, q.x, q.y, q.z, q.w)
        refused = self.driver.counts["odometry_refused"]
        key = self.driver.add_odometry_xyzquat(stamp_ns(msg.header) * 1e-9, values)
        if self.driver.counts["odometry_refused"] > refused:
            return  # no pose to correct
        if self.driver.counts["loops"] > self._loops_optimised:  # a waiting candidate came in
            self._optimise_and_publish()
        elif key is not None:
            self.driver.update()
            if key % self.publish_every == 0:
                self.publish()
        self.publish_correction(msg, pose_from_xyzquat(*values))

    def publish_correction(self, msg: Odometry, pose: Any) -> None:
        """map -> odom (topic, TF) and the corrected odometry, for one odometry message."""
        correction = self.driver.map_to_odom()
        odom_frame = msg.header.frame_id or "odom"
        tf = TransformStamped()
        tf.header.stamp = msg.header.stamp
        tf.header.frame_id, tf.child_frame_id = self.map_frame, odom_frame
        t, r = tf.transform.translation, tf.transform.rotation
        t.x, t.y, t.z = (float(v) for v in correction[:3, 3])
        r.x, r.y, r.z, r.w = quat_from_matrix(correction[:3, :3])
        self.map_to_odom_pub.publish(tf)
        if self.tf_broadcaster is not None:
            self.tf_broadcaster.sendTransform(tf)
        corrected = odometry_msg(correction @ pose, stamp_ns(msg.header), self.map_frame, msg.child_frame_id)
        corrected.pose.covariance = msg.pose.covariance
        corrected.twist = msg.twist  # in the child frame: a map correction leaves it as it is
        self.corrected_pub.publish(corrected)

    def on_save_map(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Write the optimised keyframe centres to ``map_path`` (binary PLY)."""
        from pathlib import Path as FilePath

        from mptf_ros.mapping.slam_files import write_ply

        trajectory = self.driver.trajectory()
        if not trajectory:
            response.success, response.message = False, "no keyframe yet: nothing to save"
            return response
        try:
            path = write_ply(FilePath(self.map_path), np.array([T[:3, 3] for _, T in trajectory]))
        except OSError as err:
            response.success, response.message = False, f"cannot write {self.map_path}: {err}"
            return response
        response.success, response.message = True, f"{len(trajectory)} keyframe centres written to {path}"
        return response

    def on_candidates(self, msg: Float64MultiArray) -> None:
        try:
            candidates = decode(msg)
        except ValueError as err:
            self.node_counts["malformed_messages"] += 1
            self._last_problem = f"loop candidate message skipped: {err}"
            self.get_logger().warning(self._last_problem, throttle_duration_sec=self.cfg.log_throttle_s)
            return
        self.driver.add_candidates(candidates)
        if self.driver.counts["loops"] > self._loops_optimised:
            self._optimise_and_publish()

    # -- diagnostics -----------------------------------------------------------------------

    def diagnostics_values(self) -> dict[str, object]:
        values: dict[str, object] = dict(self.driver.counts)
        values.update(self.node_counts)
        values["waiting"] = self.driver.waiting
        values["loops_in_graph"] = len(self.driver.graph.loops)
        correction = self.driver.map_to_odom()
        values["map_to_odom_x"], values["map_to_odom_y"], values["map_to_odom_z"] = (float(v) for v in correction[:3, 3])
        return values

    def _warning(self, values: dict[str, object]) -> str | None:
        """WARN (the newest problem in words) while a problem counter grew in the last
        ``WARN_WINDOW_S`` seconds; None (OK) otherwise."""
        now = time.monotonic()
        recent = False
        for key in PROBLEMS:
            count = int(values.get(key, 0))  # type: ignore[call-overload]
            seen = self._problem_seen.get(key, (0, -math.inf))
            if count > seen[0]:
                seen = (count, now)
                self._problem_seen[key] = seen
            recent = recent or now - seen[1] <= WARN_WINDOW_S
        return (self._last_problem or "messages skipped") if recent else None

    def publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        warn = self._warning(values)
        self.diagnostics_pub.publish(diagnostics_msg("mptf_ros: pose_graph", values, warn,
                                                     self.get_clock().now().nanoseconds))

    # -- output ----------------------------------------------------------------------------

    def _optimise_and_publish(self) -> None:
        self.driver.optimize()
        self._loops_optimised = self.driver.counts["loops"]
        self.publish()

    def publish(self) -> None:
        trajectory = self.driver.trajectory()
        if not trajectory:
            return
        frame = self.frame_id
        path = Path()
        path.header.frame_id = frame
        _to_stamp(path.header.stamp, trajectory[-1][0])
        for stamp, T in trajectory:
            ps = PoseStamped()
            ps.header.frame_id = frame
            _to_stamp(ps.header.stamp, stamp)
            ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in T[:3, 3])
            qx, qy, qz, qw = quat_from_matrix(T[:3, :3])
            ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z, ps.pose.orientation.w = qx, qy, qz, qw
            path.poses.append(ps)
        self.path_pub.publish(path)
        self.markers_pub.publish(self._markers(path.header))
        centres = np.array([T[:3, 3] for _, T in trajectory], dtype=np.float32)
        self.map_pub.publish(cloud_to_msg(centres, None, stamp_ns(path.header), frame))

    def _markers(self, header: Any) -> MarkerArray:
        """One line per loop between its optimised keyframes: green when the optimised graph
        agrees with it (residual under 1 m), red when the robust kernel overruled it."""
        lines = Marker()
        lines.header = header
        lines.ns, lines.id = "loops", 0
        lines.type, lines.action = Marker.LINE_LIST, Marker.ADD
        lines.scale.x = 0.3
        lines.pose.orientation.w = 1.0
        poses = self.driver.graph.poses()
        for loop, metres, _ in self.driver.graph.loop_errors():
            color = ColorRGBA(r=0.1, g=0.9, b=0.2, a=1.0) if metres < 1.0 else ColorRGBA(r=1.0, g=0.1, b=0.1, a=1.0)
            for key in (loop.key_query, loop.key_match):
                x, y, z = (float(v) for v in poses[key][:3, 3])
                lines.points.append(Point(x=x, y=y, z=z))
                lines.colors.append(color)
        if not lines.points:
            lines.action = Marker.DELETE
        return MarkerArray(markers=[lines])

    def shutdown(self) -> bool:
        """Final optimisation and the trajectory file, when one was asked for (written even
        with no keyframe: an empty file); False when the file could not be written."""
        counts = self.driver.counts
        try:
            if counts["keyframes"]:
                self.driver.optimize()  # a failure leaves the last good estimate
        except Exception as err:  # noqa: BLE001 - the trajectory is written all the same
            print(f"pose_graph: final optimisation failed, writing the last good estimate: {err!r}", flush=True)
        ok = True
        if self.trajectory_path:
            try:
                out = self.driver.write_tum(self.trajectory_path)
                print(f"pose_graph: optimised trajectory ({counts['keyframes']} keyframes) written to {out}", flush=True)
            except (OSError, ValueError) as err:
                print(f"pose_graph: writing the trajectory to {self.trajectory_path} failed: {err}", file=sys.stderr,
                      flush=True)
                ok = False
        skipped = {k: v for k, v in {**counts, **self.node_counts}.items() if k in PROBLEMS and v}
        print(
            f"pose_graph: {counts['keyframes']} keyframes from {counts['odometry']} odometry messages, "
            f"{counts['loops']} loops of {counts['candidates']} candidates, {self.driver.waiting} still waiting for "
            f"odometry; skipped: {', '.join(f'{k} {v}' for k, v in skipped.items()) or 'none'}",
            flush=True,
        )
        return ok


def _tf_broadcaster(node: Node) -> Any:
    """A ``tf2_ros.TransformBroadcaster`` on a ROS machine; None (said once) where tf2_ros is
    not importable (the PyPI wheels have no tf2_ros)."""
    try:
        from tf2_ros import TransformBroadcaster
    except ImportError:
        node.get_logger().info("tf2_ros is not importable: map -> odom goes out on the topic only, not on TF")
        return None
    return TransformBroadcaster(node)


def main(args: list[str] | None = None) -> None:
    rclpy.init(args=args)
    try:
        node = PoseGraphNode()
    except (ValueError, rclpy.exceptions.InvalidParameterTypeException) as err:
        # a bad parameter (PoseGraphConfig's line, or ROS's for a value of the wrong type): one line, exit status 1
        print(f"pose_graph: {err}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        raise SystemExit(1) from None
    written = False
    try:
        rclpy.spin(node)  # Ctrl-C and SIGTERM end it (rclpy's signal handlers)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001 - callbacks are guarded; this is rclpy itself
        print(f"pose_graph: stopped by an error, the trajectory is written all the same:\n{traceback.format_exc()}",
              file=sys.stderr, flush=True)
    finally:
        written = node.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if not written:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
