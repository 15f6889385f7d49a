"""PointCloud2 decoding of real driver layouts, built with real rclpy and with rosbags."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA, real_scan_path

from mptf_ros.config import load_config
from mptf_ros.mapping.odometry import point_times
from mptf_ros.sensors.detect import ring_values
from mptf_ros.sensors.pointcloud import AUTO_INTENSITY, cloud_from_msg, load_scan

F32, F64, U8, U16, U32, I16, I32 = 7, 8, 2, 4, 6, 3, 5
NP = {F32: "f4", F64: "f8", U8: "u1", U16: "u2", U32: "u4", I16: "i2", I32: "i4"}

# name -> (point_step, [(field, offset, datatype)])
LAYOUTS = {
    "velodyne_xyzirt": (22, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("ring", 16, U16), ("time", 18, F32)]),
    "velodyne_pcl": (32, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("ring", 20, U16), ("time", 24, F32)]),
    "ouster_original": (
        48,
        [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("t", 20, U32), ("reflectivity", 24, U16),
         ("ring", 26, U16), ("ambient", 28, U16), ("range", 32, U32)],
    ),
    "livox": (26, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("tag", 16, U8), ("line", 17, U8), ("timestamp", 18, F64)]),
    "hesai_robosense": (26, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("ring", 16, U16), ("timestamp", 18, F64)]),
    "nuscenes": (20, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("ring", 16, F32)]),
    "autoware": (16, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, U8), ("return_type", 13, U8), ("channel", 14, U16)]),
}


def pack(values: dict[str, np.ndarray], fields, point_step: int, height: int = 1, row_pad: int = 0, big: bool = False) -> tuple[bytes, int]:
    """Pack per-field arrays into PointCloud2 bytes, with an optional padding at each row's end."""
    n = len(next(iter(values.values())))
    width = n // height
    order = ">" if big else "<"
    dtype = np.dtype({"names": [f[0] for f in fields], "formats": [order + NP[f[2]] for f in fields],
                      "offsets": [f[1] for f in fields], "itemsize": point_step})
    rec = np.zeros(n, dtype=dtype)
    for name, _, _ in fields:
        rec[name] = values[name]
    rows = rec.view(np.uint8).reshape(height, width * point_step)
    if row_pad:
        rows = np.hstack([rows, np.full((height, row_pad), 0xAB, dtype=np.uint8)])
    return rows.tobytes(), width * point_step + row_pad


def rclpy_msg(data: bytes, fields, point_step, row_step, height, width, big=False, stamp=(12, 345)):
    from sensor_msgs.msg import PointCloud2, PointField

    msg = PointCloud2()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.header.frame_id = "lidar"
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    msg.is_bigendian = big
    msg.point_step, msg.row_step = point_step, row_step
    msg.data = data
    msg.is_dense = False
    return msg


def rosbags_msg(data: bytes, fields, point_step, row_step, height, width, big=False, stamp=(12, 345)):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp[0], nanosec=stamp[1]), frame_id="lidar")
    pf = T["sensor_msgs/msg/PointField"]
    return T["sensor_msgs/msg/PointCloud2"](
        header=header, height=height, width=width, fields=[pf(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
        is_bigendian=big, point_step=point_step, row_step=row_step, data=np.frombuffer(data, dtype=np.uint8).copy(), is_dense=False,
    )


BUILDERS = {"rclpy": rclpy_msg, "rosbags": rosbags_msg}


def random_points(rng, n, fields, nan_every: int = 0):
    vals = {}
    xyz = rng.uniform(-50, 50, size=(n, 3)).astype(np.float32)
    if nan_every:
        xyz[::nan_every] = np.nan
    vals["x"], vals["y"], vals["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    for name, _, dt in fields[3:]:
        hi = 255 if dt in (U8, F32, F64) else 1000
        vals[name] = rng.integers(0, hi, size=n).astype(NP[dt])
    return vals, xyz


@pytest.mark.parametrize("builder", sorted(BUILDERS))
@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_driver_layouts_decode(layout, builder, rng):
    point_step, fields = LAYOUTS[layout]
    organized = layout == "ouster_original"
    height = 16 if organized else 1
    vals, xyz = random_points(rng, 16 * 64, fields, nan_every=7 if organized else 0)
    data, row_step = pack(vals, fields, point_step, height=height)
    msg = BUILDERS[builder](data, fields, point_step, row_step, height, len(xyz) // height)
    cloud = cloud_from_msg(msg)
    finite = np.isfinite(xyz).all(axis=1)
    np.testing.assert_array_equal(cloud.xyz, xyz[finite])
    np.testing.assert_array_equal(cloud.intensity, vals["intensity"][finite].astype(np.float32))
    assert cloud.xyz.dtype == np.float32 and cloud.intensity.dtype == np.float32
    assert cloud.stamp_ns == 12 * 1_000_000_000 + 345 and cloud.frame_id == "lidar"
    if organized:
        assert len(cloud) == finite.sum() < len(xyz)
        # Ouster users may read reflectivity as intensity.
        refl = cloud_from_msg(msg, intensity_field="reflectivity")
        np.testing.assert_array_equal(refl.intensity, vals["reflectivity"][finite].astype(np.float32))
    # "auto" (the config's default) reads reflectivity where a cloud has it, else intensity;
    # the ring and time readers keep the same points in the same order
    auto = cloud_from_msg(msg, intensity_field=AUTO_INTENSITY)
    expected = vals["reflectivity"] if organized else vals["intensity"]
    np.testing.assert_array_equal(auto.intensity, expected[finite].astype(np.float32))
    np.testing.assert_array_equal(auto.xyz, xyz[finite])
    rings = ring_values(msg, AUTO_INTENSITY)
    assert rings is None or len(rings) == len(auto)
    times = point_times(msg, AUTO_INTENSITY)
    assert times is None or len(times) == len(auto)


@pytest.mark.parametrize("builder", sorted(BUILDERS))
def test_big_endian_row_padding_float64_and_int_fields(builder, rng):
    fields = [("x", 0, F64), ("y", 8, F64), ("z", 16, F64), ("pad", 24, U32), ("intensity", 28, I16)]
    vals, xyz = random_points(rng, 4 * 50, [("x", 0, F64), ("y", 8, F64), ("z", 16, F64), ("pad", 24, U32), ("intensity", 28, I16)])
    data, row_step = pack(vals, fields, 32, height=4, row_pad=12, big=True)
    msg = BUILDERS[builder](data, fields, 32, row_step, 4, 50, big=True)
    cloud = cloud_from_msg(msg)
    np.testing.assert_allclose(cloud.xyz, xyz, rtol=1e-6)
    np.testing.assert_array_equal(cloud.intensity, vals["intensity"].astype(np.float32))


def test_missing_intensity_gives_zeros_and_one_warning(rng, caplog):
    import mptf_ros.sensors.pointcloud as pc

    pc._warned_missing_intensity.clear()
    fields = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32)]
    vals, xyz = random_points(rng, 100, fields)
    data, row_step = pack(vals, fields, 12)
    msg = rclpy_msg(data, fields, 12, row_step, 1, 100)
    with caplog.at_level(logging.WARNING, logger="mptf_ros.pointcloud"):
        for _ in range(3):
            cloud = cloud_from_msg(msg)
    assert (cloud.intensity == 0).all() and len(cloud) == 100
    assert sum("no 'intensity' field" in r.message for r in caplog.records) == 1
    caplog.clear()
    # Geometry-only mode ignores intensity without a warning.
    pc._warned_missing_intensity.clear()
    with caplog.at_level(logging.WARNING, logger="mptf_ros.pointcloud"):
        geo = cloud_from_msg(msg, intensity_field=None)
    assert (geo.intensity == 0).all() and not caplog.records


def test_nonfinite_points_dropped_with_one_mask(rng):
    point_step, fields = LAYOUTS["velodyne_xyzirt"]
    vals, xyz = random_points(rng, 50, fields)
    vals["y"][3] = np.inf
    vals["intensity"] = vals["intensity"].astype(np.float32)
    vals["intensity"][5] = np.nan
    data, row_step = pack(vals, fields, point_step)
    cloud = cloud_from_msg(rclpy_msg(data, fields, point_step, row_step, 1, 50))
    keep = np.ones(50, bool)
    keep[[3, 5]] = False
    np.testing.assert_array_equal(cloud.xyz, xyz[keep])
    np.testing.assert_array_equal(cloud.intensity, vals["intensity"][keep])


def _good():
    point_step, fields = LAYOUTS["velodyne_xyzirt"]
    vals, _ = random_points(np.random.default_rng(0), 10, fields)
    data, row_step = pack(vals, fields, point_step)
    return data, fields, point_step, row_step


@pytest.mark.parametrize("builder", sorted(BUILDERS))
def test_malformed_messages_raise_value_error_naming_the_problem(builder):
    data, fields, point_step, row_step = _good()
    make = BUILDERS[builder]
    cases = {
        "data has": make(data[:-5], fields, point_step, row_step, 1, 10),
        "no 'x' field": make(data, fields[1:], point_step, row_step, 1, 10),
        "unknown datatype 9": make(data, [*fields[:3], ("intensity", 12, 9)], point_step, row_step, 1, 10),
        "does not fit in point_step": make(data, [*fields[:3], ("intensity", 20, F32)], point_step, row_step, 1, 10),
        "row_step": make(data, fields, point_step, point_step * 5, 1, 10),
        "point_step must be positive": make(b"", fields, 0, 0, 1, 0),
    }
    for expected, msg in cases.items():
        with pytest.raises(ValueError, match=expected):
            cloud_from_msg(msg)


def test_duplicate_fields_and_negative_sizes_are_refused_by_name():
    data, fields, point_step, row_step = _good()
    # x defined twice, the second time over the ring field: the last definition used to win
    twice = rosbags_msg(data, [*fields, ("x", 16, U16)], point_step, row_step, 1, 10)
    with pytest.raises(ValueError, match="defines field 'x' more than once"):
        cloud_from_msg(twice)
    with pytest.raises(ValueError, match="more than once"):
        cloud_from_msg(rclpy_msg(data, [*fields, ("x", 16, U16)], point_step, row_step, 1, 10))
    # rosbags messages take any int: a negative width used to decode as an empty cloud
    for height, width, name in ((1, -10, "width"), (-1, 10, "height"), (-1, -1, "height")):
        with pytest.raises(ValueError, match=f"PointCloud2 {name} must not be negative"):
            cloud_from_msg(rosbags_msg(data, fields, point_step, row_step, height, width))


@pytest.mark.parametrize("bag,valid,total", [("os0_32_bag", 21631, 32768), ("os2_128_bag", 119682, 131072)])
def test_real_ouster_frames_decode(bag, valid, total):
    path = SHARED_DATA / "ouster" / bag
    if not path.exists():
        pytest.skip(f"{path} not present (../shared/data absent)")
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        (conn,) = [c for c in reader.connections if c.topic == "/ouster/points"]
        (_, _, raw), = list(reader.messages(connections=[conn]))
        msg = reader.deserialize(raw, conn.msgtype)
    assert msg.height * msg.width == total and msg.height > 1
    cloud = cloud_from_msg(msg)
    assert len(cloud) == valid
    assert np.isfinite(cloud.xyz).all() and cloud.intensity.max() > 0
    ranges = np.linalg.norm(cloud.xyz, axis=1)
    assert 0.1 < np.median(ranges) < 100.0
    # The config's default reads the calibrated 0..255 reflectivity the presets and networks
    # expect, not ouster-ros's intensity: the signal in photon counts (thousands close by)
    default = cloud_from_msg(msg, load_config(None).intensity_field)
    assert len(default) == valid and cloud.intensity.max() > 1000 >= 255 >= default.intensity.max() > 0


def test_load_scan_formats(tmp_path):
    kitti = load_scan(real_scan_path("kitti"), "kitti")
    assert 120_000 < len(kitti) < 130_000 and kitti.intensity.max() <= 1.0
    nus = load_scan(real_scan_path("nuscenes"), "nuscenes")
    assert len(nus) == 34688 and nus.intensity.max() > 1.0
    assert nus.stamp_ns == 1532402927647951 * 1000
    nclt = load_scan(real_scan_path("nclt"), "nclt")
    assert len(nclt) == 23546
    # Used as stored: the ground is below the sensor (most points have negative z).
    assert np.median(nclt.xyz[:, 2]) < 0
    elev = np.degrees(np.arctan2(nclt.xyz[:, 2], np.hypot(nclt.xyz[:, 0], nclt.xyz[:, 1])))
    assert -40 < np.percentile(elev, 1) < -25 and np.percentile(elev, 99) < 8
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x00" * 15)
    with pytest.raises(ValueError, match="whole number"):
        load_scan(bad, "kitti")
    with pytest.raises(ValueError, match="unknown scan format"):
        load_scan(bad, "pcd")


@pytest.mark.parametrize("builder", sorted(BUILDERS))
def test_ring_and_time_readers_keep_exactly_the_decoders_points(builder, rng):
    """One mask for the decoder and the ring / time readers, also where they used to differ:
    float64 coordinates beyond float32's range become inf in the decoder and are dropped; the
    ring reader tested them in float64 and kept them, so rings and points no longer lined up."""
    fields = [("x", 0, F64), ("y", 8, F64), ("z", 16, F64), ("intensity", 24, F32), ("ring", 28, U16), ("time", 30, F32)]
    n = 60
    vals = {"x": rng.uniform(-50, 50, n), "y": rng.uniform(-50, 50, n), "z": rng.uniform(-5, 5, n),
            "intensity": rng.uniform(0, 255, n).astype(np.float32), "ring": (np.arange(n) % 32).astype(np.uint16),
            "time": np.linspace(0, 0.099, n).astype(np.float32)}
    vals["x"][[4, 40]] = 1e39  # finite in float64, inf in float32
    vals["y"][9] = np.nan
    vals["intensity"][21] = np.inf
    data, row_step = pack(vals, fields, 34, height=2, row_pad=4, big=True)
    msg = BUILDERS[builder](data, fields, 34, row_step, 2, n // 2, big=True)
    keep = np.ones(n, bool)
    keep[[4, 40, 9, 21]] = False
    cloud = cloud_from_msg(msg)
    assert len(cloud) == keep.sum()
    np.testing.assert_array_equal(ring_values(msg), vals["ring"][keep])
    np.testing.assert_allclose(point_times(msg), vals["time"][keep].astype(np.float64), atol=1e-7)
    geometry_only = np.ones(n, bool)
    geometry_only[[4, 40, 9]] = False  # the intensity's inf does not count without an intensity field
    np.testing.assert_array_equal(ring_values(msg, None), vals["ring"][geometry_only])
    assert len(cloud_from_msg(msg, None)) == geometry_only.sum()
