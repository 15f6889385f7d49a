"""Sensor presets of the LiDARs robots carry: datasheet beams, SensorConfig, the world's models,
the drivers' layouts, and the Ouster presets against the real Ouster frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA

from mptf_ros.config import load_config
from mptf_ros.descriptors.projection import range_image
from mptf_ros.sensors.detect import ring_values
from mptf_ros.sensors.lidar_specs import LIDAR_SPECS
from mptf_ros.sensors.pointcloud import cloud_from_msg
from mptf_ros.sensors.sensor_config import SENSOR_PRESETS, SensorConfig
from mptf_ros.world import LidarModel, WorldError
from mptf_ros.world.sensor import WORLD_SENSORS

OUSTER = SHARED_DATA / "ouster"


def _ouster_msg(bag: str):
    from rosbags.highlevel import AnyReader

    path = OUSTER / bag
    if not path.exists():
        pytest.skip(f"real Ouster frame {path} not present (../shared/data absent)")
    with AnyReader([path]) as reader:
        con, _, raw = next(iter(reader.messages()))
        return reader.deserialize(raw, con.msgtype)


def test_dataset_presets_keep_their_names_and_numbers() -> None:
    assert SENSOR_PRESETS[:3] == ("nuscenes", "kitti", "nclt")
    assert SensorConfig.nuscenes() == SensorConfig(name="nuscenes", height=32, width=1056, fov_up=10.67, fov_down=-30.67,
                                                   max_range=80.0, min_range=1.0, intensity_max=255.0, scan_rate_hz=20.0)
    assert SensorConfig.kitti() == SensorConfig(name="kitti", height=64, fov_up=3.0, fov_down=-25.0, intensity_max=1.0,
                                                scan_rate_hz=10.0)
    assert SensorConfig.nclt() == SensorConfig(name="nclt", height=32, fov_up=4.0, fov_down=-35.0, scan_rate_hz=10.0)


@pytest.mark.parametrize("name", SENSOR_PRESETS[3:])
def test_datasheet_preset_has_a_row_per_beam_centred_on_it(name: str) -> None:
    spec = LIDAR_SPECS[name]
    cfg = SensorConfig.preset(name)
    assert cfg == getattr(SensorConfig, name)() and cfg.name == name
    assert SensorConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.height == spec.beams and (cfg.width, cfg.max_range, cfg.min_range) == (1056, 80.0, 1.0)
    assert cfg.intensity_max == 255.0 and cfg.scan_rate_hz == 10.0
    el = np.asarray(spec.elevations_deg)
    assert np.all(np.diff(el) < 0), "beams are listed top first, each once"
    # every beam seen at 15 m from its origin (above the frame origin on an Ouster): evenly
    # spaced beams each fill their own row, the others (dense near the horizon) share rows
    az = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    e, a = np.radians(np.repeat(el, len(az))), np.tile(az, len(el))
    xyz = 15.0 * np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], 1)
    xyz[:, 2] += spec.origin_z_m
    img = range_image(xyz.astype(np.float32), np.zeros(len(xyz), np.float32), cfg)
    rows = int((img[0] > 0).any(axis=1).sum())
    uniform = np.ptp(np.diff(el)) < 1e-6
    assert rows == spec.beams if uniform else rows >= 0.45 * spec.beams, rows
    assert spec.source


def test_unknown_preset_is_refused_with_the_list() -> None:
    with pytest.raises(ValueError, match="unknown sensor preset 'velodyne'.*os1_64"):
        SensorConfig.preset("velodyne")
    with pytest.raises(WorldError, match="no LiDAR model for sensor 'nclt'"):
        LidarModel.preset("nclt")


@pytest.mark.parametrize(("bag", "name"), [("os0_32_bag", "os0_32"), ("os2_128_bag", "os2_128")])
def test_ouster_presets_fit_the_real_frames(bag: str, name: str) -> None:
    msg = _ouster_msg(bag)
    cloud = cloud_from_msg(msg)
    ring = ring_values(msg)
    cfg, spec = SensorConfig.preset(name), LIDAR_SPECS[name]
    assert msg.height == cfg.height == spec.beams and ring.shape == (len(cloud),)
    r = np.linalg.norm(cloud.xyz, axis=1)
    el = np.degrees(np.arcsin(cloud.xyz[:, 2] / r))
    # seen from the beams' origin (origin_z above the frame's), every ring's returns sit on
    # the preset's beam of that ring (ring 0 = top), nearer to it than to any other beam
    beam_xyz = cloud.xyz.astype(np.float64) - [0.0, 0.0, spec.origin_z_m]
    el_beam = np.degrees(np.arcsin(beam_xyz[:, 2] / np.linalg.norm(beam_xyz, axis=1)))
    beams = np.asarray(spec.elevations_deg)
    spacing = (spec.top - spec.bottom) / (spec.beams - 1)
    seen = np.array([np.median(el_beam[ring == k]) for k in range(cfg.height)])
    np.testing.assert_array_equal(np.abs(seen[:, None] - beams[None, :]).argmin(axis=1), np.arange(cfg.height))
    assert np.median(np.abs(seen - beams)) < 0.3 * spacing
    hist, _ = np.histogram(el, bins=np.linspace(cfg.fov_down, cfg.fov_up, cfg.height + 1))
    assert np.mean((el >= cfg.fov_down) & (el <= cfg.fov_up)) > 0.99
    assert np.count_nonzero(hist) >= 0.85 * cfg.height
    # projected with the preset, each beam's returns land in its own row or the next one
    v = np.clip(np.floor((cfg.fov_up - el) / (cfg.fov_up - cfg.fov_down) * cfg.height), 0, cfg.height - 1)
    assert np.mean(np.abs(v - ring) <= 1) > (0.99 if name == "os0_32" else 0.9)


@pytest.mark.parametrize("name", WORLD_SENSORS)
def test_world_models_fire_the_preset_beams(name: str) -> None:
    model = LidarModel.preset(name)
    cfg = SensorConfig.preset(name)
    assert model.beams == cfg.height and model.scan_rate_hz == cfg.scan_rate_hz
    assert model.intensity_max == cfg.intensity_max
    if name in LIDAR_SPECS:
        assert model.elevations_deg == LIDAR_SPECS[name].elevations_deg
        assert model.azimuth_steps == LIDAR_SPECS[name].azimuth_steps


def test_driver_layouts_of_the_simulated_presets(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    from mptf_ros.world import Town, simulate_drive, write_rosbag

    town = Town.generate(11)
    expect = {"vlp16": (22, 1, "time"), "pandar_xt32": (26, 1, "timestamp"), "os1_32": (48, 32, "reflectivity")}
    for name, (step, height, extra) in expect.items():
        frames = simulate_drive(town, name, frames=1, traffic=False)
        out = write_rosbag(tmp_path / name, frames, name)
        with AnyReader([out]) as reader:
            con = [c for c in reader.connections if c.topic == "/points"][0]
            _, _, raw = next(iter(reader.messages(connections=[con])))
            msg = reader.deserialize(raw, con.msgtype)
        names = [f.name for f in msg.fields]
        assert (msg.point_step, msg.height, extra in names, "ring" in names) == (step, height, True, True)
        cloud, f = cloud_from_msg(msg), frames[0]
        # the same points (an organized Ouster cloud holds them row by row, NaN elsewhere)
        key = lambda p: p[np.lexsort(p.T)]  # noqa: E731
        np.testing.assert_array_equal(key(cloud.xyz), key(f.xyz))
        ring = ring_values(msg)
        top_first = f.ring if name != "vlp16" else LidarModel.preset(name).beams - 1 - f.ring.astype(np.int64)
        assert sorted(ring.tolist()) == sorted(top_first.tolist())
        if name == "os1_32":  # the decoder's default field is the signal; reflectivity is 0..255
            refl = cloud_from_msg(msg, "reflectivity").intensity
            assert refl.max() <= 255 and cloud.intensity.max() > refl.max()
            # what the node, replay and slam read by default (intensity_field: auto)
            np.testing.assert_array_equal(cloud_from_msg(msg, load_config(None).intensity_field).intensity, refl)
