"""Map once, localise forever: the robot's pose in a saved map, composed from the map keyframe's
pose, the verified registration and the LiDAR's mounting, with the registration's covariance;
and the whole chain (``mptf slam --save-map``, then the node in ``mode: localization``)
against the ground truth."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.map_pose import map_pose
from mptf_ros.poses import invert, pose_from_xyzrpy, quat_from_matrix, relative_in_base, yaw_of
from mptf_ros.verification.registration import COVARIANCE_FLOOR_M, registration_covariance


def _candidate(T_base: np.ndarray) -> LoopCandidate:
    qx, qy, qz, qw = quat_from_matrix(T_base[:3, :3])
    x, y, z = T_base[:3, 3]
    return LoopCandidate(query_stamp=12.5, match_stamp=3.0, query_id=40, match_id=7, distance=0.3, yaw=yaw_of(T_base),
                         x=x, y=y, z=z, qx=qx, qy=qy, qz=qz, qw=qw, fitness=0.9)


def test_the_map_pose_composes_the_keyframe_pose_the_registration_and_the_mounting() -> None:
    """A robot whose LiDAR sits 1.2 m ahead and 1.5 m up, yawed 10 degrees, 4 m beside and
    turned 30 degrees from a map keyframe that is itself far from the map origin: the pose
    must be the robot's true base pose in the map, not the identity nor the LiDAR's."""
    lidar_to_base = pose_from_xyzrpy([1.2, 0.0, 1.5, 0.0, 0.02, math.radians(10)])
    base_match = pose_from_xyzrpy([120.0, -45.0, 0.3, 0.0, 0.0, math.radians(135)])  # the keyframe's robot, in the map
    base_query = base_match @ pose_from_xyzrpy([0.5, 4.0, 0.0, 0.0, 0.0, math.radians(30)])
    lidar_match, lidar_query = base_match @ lidar_to_base, base_query @ lidar_to_base
    T_lidar = invert(lidar_match) @ lidar_query  # T_match_query between the LiDAR frames: what GICP finds
    cand = _candidate(relative_in_base(T_lidar, lidar_to_base))  # as the recognizer publishes it
    cov = np.diag([4e-3, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])  # uncertain along the query LiDAR's x
    found = map_pose(cand, lidar_match, lidar_to_base, cov)
    assert found is not None and (found.query_id, found.match_id, found.stamp_s) == (40, 7, 12.5)
    assert np.allclose(found.pose, base_query, atol=1e-9)
    # the uncertain direction, turned into the map: the query LiDAR's x axis
    axis = lidar_query[:3, 0]
    assert found.covariance[:3, :3] @ axis == pytest.approx(4e-3 * axis, abs=1e-9)
    assert np.linalg.eigvalsh(found.covariance)[0] > 0
    assert map_pose(cand, None, lidar_to_base, cov) is None  # a map keyframe without a pose gives none


def test_the_registration_covariance_is_positive_definite_and_floored() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    H = A @ A.T * 1e4
    cov = registration_covariance(H, error=50.0, inliers=1200)
    assert np.all(np.isfinite(cov)) and np.linalg.eigvalsh(cov)[0] > 0
    assert cov[0, 0] >= COVARIANCE_FLOOR_M ** 2
    for bad in (np.zeros((6, 6)), np.full((6, 6), np.nan), np.eye(3)):
        floor = registration_covariance(bad, error=1.0, inliers=100)
        assert np.all(np.isfinite(floor)) and np.linalg.eigvalsh(floor)[0] > 0


def test_slam_saves_a_map_the_node_localises_in(ros_env: dict[str, str], tmp_path: Path) -> None:
    """The whole chain on a short two-session drive: ``mptf slam`` maps session 0 and saves a
    localisation map (optimised keyframe poses, their clouds); the node, given only
    ``mode: localization`` and the map, publishes the robot's pose in the map for session 1,
    right against the ground truth (after the map frame, session 0's odometry frame, is laid
    onto the ground truth's by the map keyframes), every covariance positive definite."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from test_node import EXE, REPO, Peer, wait_for
    from typer.testing import CliRunner

    from mptf_ros.cli.main import app
    from mptf_ros.database import DescriptorDatabase
    from mptf_ros.datasets.rosbag import BagClouds
    from mptf_ros.evaluation.trajectory_error import rigid_alignment
    from mptf_ros.poses import pose_of_msg
    from mptf_ros.ros.place_recognizer_node import OUTPUT_QOS
    from mptf_ros.world import Town, simulate_drive, write_rosbag

    town = Town.generate(7)
    bags = [write_rosbag(tmp_path / f"session_{k}", simulate_drive(town, "nuscenes", frames=30, stride=10, session=k,
                                                                  traffic=False), "nuscenes") for k in range(2)]
    config = tmp_path / "sc.yaml"
    config.write_text("descriptor: scan_context\ndistance_threshold: 0.3\n")
    path = tmp_path / "map.mptfdb"
    result = CliRunner().invoke(app, ["slam", str(bags[0]), "--odom-topic", "/odom", "--config", str(config),
                                      "--save-map", str(path), "--out", str(tmp_path / "slam"), "--no-progress"])
    assert result.exit_code == 0, result.output
    db = DescriptorDatabase.load(path)
    map_gt = BagClouds(bags[0]).gt
    rows = [(db.pose(int(k)), map_gt.lookup(db.stamp(int(k)))) for k in db.keyframe_ids]
    align = rigid_alignment(np.stack([m[:3, 3] for m, _ in rows]), np.stack([g[:3, 3] for _, g in rows]))
    queries = [(c, gt) for c, _, gt in BagClouds(bags[1])]

    import subprocess

    proc = subprocess.Popen([str(EXE), "--ros-args", "-p", "mode:=localization", "-p", f"database_path:={path}",
                             "-p", "descriptor:=scan_context", "-p", "distance_threshold:=0.3",
                             "-p", "initial_pose_topic:=/initialpose"],
                            env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    peer = Peer()
    got: list = []
    lock = threading.Lock()
    peer.node.create_subscription(PoseWithCovarianceStamped, "/mptf/map_pose", lambda m: (lock.acquire(), got.append(m),
                                                                                          lock.release()), OUTPUT_QOS)
    try:
        wait_for(lambda: peer.clouds.get_subscription_count() > 0 and peer.node.count_publishers("/mptf/map_pose") > 0,
                 60, "the node", proc)
        from mptf_ros.ros.conversions import cloud_to_msg

        # Where the robot starts, as RViz's 2D Pose Estimate says it (the map frame is session 0's
        # odometry frame), and one in another frame, refused.
        initial = peer.node.create_publisher(PoseWithCovarianceStamped, "/initialpose", OUTPUT_QOS)
        wait_for(lambda: initial.get_subscription_count() > 0, 30, "the initial pose subscription", proc)
        start = np.linalg.inv(align) @ queries[0][1]
        for frame in ("odom", "map"):
            msg = PoseWithCovarianceStamped()
            msg.header.frame_id = frame
            msg.pose.pose.position.x, msg.pose.pose.position.y = float(start[0, 3]), float(start[1, 3])
            msg.pose.pose.orientation.z = math.sin(yaw_of(start) / 2)
            msg.pose.pose.orientation.w = math.cos(yaw_of(start) / 2)
            initial.publish(msg)
        time.sleep(0.5)

        for n, (cloud, _) in enumerate(queries, start=1):
            peer.clouds.publish(cloud_to_msg(cloud.xyz, cloud.intensity, cloud.stamp_ns))
            wait_for(lambda n=n: peer.diag_value("clouds") >= n, 60, f"cloud {n}", proc)
        wait_for(lambda: peer.diag_value("verification_queue") == 0, 60, "the last checks", proc)
        time.sleep(1.0)
        assert peer.diag_value("initial_poses") == 1 and peer.diag_value("initial_pose_refused") == 1  # map_frame only
    finally:
        proc.send_signal(2)
        out, _ = proc.communicate(timeout=60)
        peer.close()
    assert proc.returncode == 0, out
    assert "refusing an initial pose: it is in frame 'odom'" in out and "tracking starts from it" in out, out
    truth = {round(c.stamp_s, 3): gt for c, gt in queries}
    errors, yaw_errors = [], []
    for m in got:
        assert m.header.frame_id == "map"
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert np.all(np.isfinite(cov)) and np.linalg.eigvalsh(cov)[0] > 0
        est = align @ pose_of_msg(m)
        gt = truth[round(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, 3)]
        errors.append(float(np.linalg.norm(est[:3, 3] - gt[:3, 3])))
        yaw_errors.append(abs(math.degrees(math.remainder(yaw_of(est) - yaw_of(gt), 2 * math.pi))))
    assert len(got) >= len(queries) // 4, f"{len(got)} map poses for {len(queries)} clouds"
    assert np.median(errors) < 0.3 and max(errors) < 1.0, errors
    assert np.median(yaw_errors) < 1.0, yaw_errors
