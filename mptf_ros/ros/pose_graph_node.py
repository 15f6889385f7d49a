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
"""

from __future__ import annotations

import math
import sys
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
from mptf_ros.mapping.loop_closure_graph import LoopClosureGraph
from mptf_ros.mapping.pose_graph import PoseGraph
from mptf_ros.poses import pose_from_xyzquat, quat_from_matrix, stamp_ns
from mptf_ros.ros.conversions import cloud_to_msg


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
        )
        self.frame_id = cfg.frame_id or cfg.map_frame
        self.publish_every = cfg.publish_every_n_keyframes
        self.trajectory_path = cfg.trajectory_path
        self._loops_optimised = 0
        self.bad_messages = 0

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
        self.create_subscription(Odometry, cfg.odom_topic, self.on_odometry, odom_qos)
        self.create_subscription(Float64MultiArray, cfg.candidates_topic, self.on_candidates, candidates_qos)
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

    def on_odometry(self, msg: Odometry) -> None:
        pos, q = msg.pose.pose.position, msg.pose.pose.orientation
        try:
            pose = pose_from_xyzquat(pos.x, pos.y, pos.z, q.x, q.y, q.z, q.w)
            key = self.driver.add_odometry(stamp_ns(msg.header) * 1e-9, pose)
        except ValueError as err:
            self._bad(f"odometry skipped: {err}")
            return
        if self.driver.counts["loops"] > self._loops_optimised:  # a waiting candidate came in
            self._optimise_and_publish()
        elif key is not None:
            self.driver.graph.update()
            if key % self.publish_every == 0:
                self.publish()
        self.publish_correction(msg, pose)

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
        corrected = Odometry()
        corrected.header.stamp = msg.header.stamp
        corrected.header.frame_id, corrected.child_frame_id = self.map_frame, msg.child_frame_id
        T = correction @ pose
        p, q = corrected.pose.pose.position, corrected.pose.pose.orientation
        p.x, p.y, p.z = (float(v) for v in T[:3, 3])
        q.x, q.y, q.z, q.w = quat_from_matrix(T[:3, :3])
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
            self._bad(f"loop candidate message skipped: {err}")
            return
        self.driver.add_candidates(candidates)
        if self.driver.counts["loops"] > self._loops_optimised:
            self._optimise_and_publish()

    def _bad(self, text: str) -> None:
        self.bad_messages += 1
        self.get_logger().warning(text, throttle_duration_sec=5.0)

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

    def shutdown(self) -> None:
        """Final optimisation and the trajectory file, when one was asked for."""
        counts = self.driver.counts
        if counts["keyframes"] == 0:
            return
        self.driver.optimize()
        if self.trajectory_path:
            out = self.driver.write_tum(self.trajectory_path)
            self.get_logger().info(f"optimised trajectory written to {out}")
        self.get_logger().info(
            f"pose_graph: {counts['keyframes']} keyframes from {counts['odometry']} odometry messages, "
            f"{counts['loops']} loops of {counts['candidates']} candidates ({counts['low_fitness']} under "
            f"min_fitness, {counts['no_pose']} without pose, {counts['no_odometry']} outside the odometry, "
            f"{counts['same_keyframe']} within one keyframe, {counts['expired']} expired, "
            f"{self.driver.waiting} still waiting for odometry), {self.bad_messages} bad messages"
        )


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
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        try:
            node.shutdown()
        except Exception as err:  # noqa: BLE001 - report, never mask the shutdown
            print(f"pose_graph: final optimisation failed: {err}")
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
