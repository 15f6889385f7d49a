"""KISS-ICP odometry (mptf_ros.mapping.odometry): per-point times of the driver layouts, deskewing of
raw synthetic sweeps, poses at the scan stamps."""

from __future__ import annotations

import numpy as np
import pytest
from test_pointcloud import LAYOUTS, pack, random_points, rclpy_msg, rosbags_msg

from mptf_ros.mapping.odometry import LidarOdometry, point_times
from conftest import ate_rmse
from mptf_ros.poses import interpolate_pose
from mptf_ros.sensors.pointcloud import cloud_from_msg
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.world import Town, drive, simulate_drive

STAMP = (1_767_603_600, 250_000_000)  # header stamp (s, ns)
STAMP_S = STAMP[0] + STAMP[1] * 1e-9


def _sweep_times(n: int) -> np.ndarray:
    return np.linspace(0.0, 0.099, n)  # seconds since the stamp, one 10 Hz sweep


@pytest.mark.parametrize("builder", [rclpy_msg, rosbags_msg])
@pytest.mark.parametrize(
    ("layout", "encode"),
    [
        ("velodyne_xyzirt", lambda t: t.astype(np.float32)),  # time f32, s since the stamp
        ("velodyne_pcl", lambda t: t.astype(np.float32)),
        ("ouster_original", lambda t: np.round(t * 1e9).astype(np.uint32)),  # t u32, ns since the stamp
        ("hesai_robosense", lambda t: STAMP_S + t),  # timestamp f64, absolute s
        ("livox", lambda t: (STAMP_S + t) * 1e9),  # timestamp f64, absolute ns
    ],
)
def test_point_times_read_each_driver_convention_for_the_decoded_points(layout, encode, builder, rng) -> None:
    point_step, fields = LAYOUTS[layout]
    organized = layout == "ouster_original"
    height = 16 if organized else 1
    vals, xyz = random_points(rng, 16 * 64, fields, nan_every=7)
    vals["intensity"] = vals["intensity"].astype(np.float32)
    vals["intensity"][3::11] = np.nan  # a NaN intensity drops its point too
    truth = _sweep_times(len(xyz))
    name = next(f for f, _, _ in fields if f in ("time", "t", "timestamp"))
    vals[name] = encode(truth)
    data, row_step = pack(vals, fields, point_step, height=height)
    msg = builder(data, fields, point_step, row_step, height, len(xyz) // height, stamp=STAMP)
    cloud = cloud_from_msg(msg)
    times = point_times(msg)
    keep = np.isfinite(xyz).all(axis=1) & np.isfinite(vals["intensity"])
    assert times is not None and len(times) == len(cloud) == keep.sum() < len(xyz)
    np.testing.assert_allclose(times, truth[keep], atol=2e-6)  # f32 seconds, f64 absolute ns: microseconds
    geometry_only = point_times(msg, intensity_field=None)  # NaN intensities no longer drop points
    assert len(geometry_only) == len(cloud_from_msg(msg, intensity_field=None)) == np.isfinite(xyz).all(axis=1).sum()


def test_point_times_is_none_without_a_time_field(rng) -> None:
    point_step, fields = LAYOUTS["nuscenes"]
    vals, xyz = random_points(rng, 100, fields)
    data, row_step = pack(vals, fields, point_step)
    assert point_times(rosbags_msg(data, fields, point_step, row_step, 1, len(xyz))) is None


@pytest.fixture(scope="module")
def town() -> Town:
    return Town.generate(3)


@pytest.fixture(scope="module")
def raw_sweeps(town: Town) -> list:
    """40 consecutive raw (motion-distorted) nuScenes sweeps at 20 Hz (about 9 m/s)."""
    return simulate_drive(town, "nuscenes", frames=40, traffic=False, motion_distortion=True)


def test_kiss_icp_deskews_raw_sweeps_and_gives_poses_at_the_stamps(town: Town, raw_sweeps) -> None:
    odometry = LidarOdometry.for_sensor(SensorConfig.nuscenes(), max_threads=1)
    poses = [odometry.register(f.xyz, f.time, f.stamp_s) for f in raw_sweeps]
    assert odometry.deskewed_frames == len(raw_sweeps) and odometry.frames == len(raw_sweeps)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)  # the odometry frame
    # After KISS-ICP's start-up (its constant-velocity model needs a few scans), poses are
    # those of the stamps (the sweep starts), not of the sweep ends half a metre further on.
    settled = range(10, len(raw_sweeps))
    truth = {i: raw_sweeps[i].pose for i in settled}
    ate = ate_rmse({i: poses[i] for i in settled}, truth, align=True)
    travelled = np.linalg.norm(truth[39][:3, 3] - truth[10][:3, 3])
    moved = np.linalg.norm(poses[39][:3, 3] - poses[10][:3, 3])
    print(f"ATE over raw sweeps 10..39: {ate:.3f} m; travelled {travelled:.2f} m, odometry {moved:.2f} m")
    assert ate < 0.05 and abs(moved - travelled) < 0.05, (ate, moved, travelled)
    # The deskewed sweep is the raw one with every point moved to where the sensor was at the
    # stamp: compare with the exact motion of the drive (the simulator's constant-velocity sweep).
    f = raw_sweeps[-1]
    end = drive(town, "nuscenes", frames=40, time_offset_s=0.05)[0][-1]
    exact = np.empty_like(f.xyz, dtype=np.float64)
    start_inv = np.linalg.inv(f.pose)
    for t in np.unique(f.time):
        on = f.time == t
        T = start_inv @ interpolate_pose(float(t), 0.0, f.pose, 0.05, end)
        exact[on] = f.xyz[on] @ T[:3, :3].T + T[:3, 3]
    late = f.time > 0.04
    deskew_error = np.linalg.norm(odometry.deskewed - exact, axis=1)
    raw_error = np.linalg.norm(f.xyz - exact, axis=1)
    print(f"late points off the exact sweep: deskewed {np.median(deskew_error[late]):.3f} m, raw {np.median(raw_error[late]):.3f} m")
    assert np.median(deskew_error[late]) < 0.05 and np.median(raw_error[late]) > 0.3


def test_a_compensated_sweep_with_constant_times_is_not_deskewed(raw_sweeps) -> None:
    # KISS-ICP divides by the sweep's time span (a zero span aborts the process): such a sweep
    # is taken as already compensated.
    odometry = LidarOdometry.for_sensor(SensorConfig.nuscenes(), max_threads=1)
    for f in raw_sweeps[:3]:
        odometry.register(f.xyz, np.zeros(len(f.xyz)), f.stamp_s)
    assert odometry.deskewed_frames == 0 and odometry.frames == 3


def test_bad_input_is_refused_with_one_line(raw_sweeps) -> None:
    from mptf_ros.mapping.odometry import OdometryError

    odometry = LidarOdometry(max_threads=1)
    f = raw_sweeps[0]
    with pytest.raises(OdometryError, match="point times"):
        odometry.register(f.xyz, f.time[:-1], f.stamp_s)
    odometry.register(f.xyz, f.time, f.stamp_s)
    with pytest.raises(OdometryError, match="increase"):
        odometry.register(f.xyz, f.time, f.stamp_s)
    with pytest.raises(OdometryError, match="min_range"):
        LidarOdometry(min_range=5.0, max_range=2.0)
