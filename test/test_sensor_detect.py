"""``sensor: auto``: the right preset for every real scan in ../shared/data and for a simulated
scan of every preset the world has, and the shipped (universal) model that serves each;
ring extraction; refusals; the model-fit rule (a model's trained envelope, a datasheet LiDAR
added without training)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import SHARED_DATA, UNIVERSAL_PRESETS, real_scan_path

from mptf_ros.sensors.detect import CloudLayout, check_model_fits, detect_from_msgs, detect_sensor, ring_values
from mptf_ros.sensors.pointcloud import Cloud, cloud_from_msg, load_scan
from mptf_ros.sensors.sensor_config import SensorConfig, beam_geometry
from mptf_ros.world import Town, simulate_drive, write_rosbag
from mptf_ros.world.sensor import WORLD_SENSORS


def _first_msg(bag: Path):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        con = [c for c in reader.connections if c.topic.endswith("points")][0]
        _, _, raw = next(iter(reader.messages(connections=[con])))
        return reader.deserialize(raw, con.msgtype)


# ------------------------------------------------------------------ real scans
@pytest.mark.parametrize("frame", ["000000", "000005", "000015"])
def test_kitti_scans_are_kitti(frame: str) -> None:
    path = real_scan_path("kitti").parent / f"{frame}.bin"
    det = detect_sensor(load_scan(path, "kitti"))
    assert det.preset == "kitti" and "intensity 0..0.99" in det.reason and det.reason.endswith("-> kitti")


def test_nuscenes_scan_is_nuscenes_with_and_without_its_ring_column() -> None:
    path = real_scan_path("nuscenes")
    cloud = load_scan(path, "nuscenes")
    ring = np.fromfile(path, dtype="<f4").reshape(-1, 5)[:, 4]
    assert detect_sensor(cloud).preset == "nuscenes"
    det = detect_sensor(cloud, ring)
    assert det.preset == "nuscenes" and det.reason.startswith("32 rings")
    assert det.sensor == SensorConfig.nuscenes()


def test_nclt_scan_is_nclt_with_and_without_its_laser_ids() -> None:
    path = real_scan_path("nclt")
    cloud = load_scan(path, "nclt")
    raw = np.fromfile(path, dtype=np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")]))
    assert detect_sensor(cloud).preset == "nclt"
    assert detect_sensor(cloud, raw["l"]).preset == "nclt"


@pytest.mark.parametrize(("bag", "preset"), [("os0_32_bag", "os0_32"), ("os2_128_bag", "os2_128")])
def test_ouster_frames_are_their_presets(bag: str, preset: str) -> None:
    path = SHARED_DATA / "ouster" / bag
    if not path.exists():
        pytest.skip(f"real Ouster frame {path} not present (../shared/data absent)")
    msg = _first_msg(path)
    det = detect_from_msgs([msg])  # the default intensity field: Ouster's signal
    assert det.preset == preset and "raw counts" in det.reason
    assert detect_from_msgs([msg], "reflectivity").preset == preset
    # without the ring field, the organized rows give the beam count
    assert detect_sensor(cloud_from_msg(msg), layout=CloudLayout.from_msg(msg)).preset == preset


# ------------------------------------------------------------------ simulated scans
@pytest.fixture(scope="module")
def town() -> Town:
    return Town.generate(11)


@pytest.fixture(scope="module")
def universal_descriptor(universal_models: Path):
    """The tiny universal model of conftest as the node builds it for ``sensor: auto``."""
    pytest.importorskip("torch")
    from mptf_ros.descriptors import MptfDescriptor

    return MptfDescriptor(universal_models / "mptf_synthetic.pt", device="cpu", cpu_threads=1)


def _served(descriptor, det, cloud: Cloud) -> None:
    """The universal model serves the detected preset: the views in its own 32-row grid with
    the preset's intensity units, a finite unit descriptor."""
    descriptor.use_input_sensor(det.sensor)
    assert descriptor.input_sensor == det.sensor and descriptor.sensor.height == 32
    assert descriptor.sensor.intensity_max == det.sensor.intensity_max
    vec, sig = descriptor.describe(cloud)
    assert np.isfinite(vec).all() and abs(float(np.linalg.norm(vec)) - 1.0) < 1e-3 and sig.any()


@pytest.mark.parametrize("name", WORLD_SENSORS)
def test_simulated_scan_of_every_preset_is_detected(town: Town, name: str, tmp_path: Path, universal_descriptor) -> None:
    frame = simulate_drive(town, name, frames=1, traffic=False)
    msg = _first_msg(write_rosbag(tmp_path / "bag", frame, name))
    det = detect_from_msgs([msg])
    assert det.preset == name, det
    _served(universal_descriptor, det, cloud_from_msg(msg))
    # the bare points (no ring, no layout): the elevation histogram alone; the HDL-32E has the
    # nuScenes car's beams, so without its driver's layout it reads as nuscenes
    plain = detect_sensor(Cloud(frame[0].xyz, frame[0].intensity))
    assert plain.preset == ("nuscenes" if name == "hdl32e" else name), plain


# ------------------------------------------------------------------ rings and refusals
def _msg(points: np.ndarray, fields: list[tuple[str, int, int]], step: int, height: int = 1, pad: int = 0):
    width = len(points) // height
    data = np.zeros((height, width * step + pad), np.uint8)
    data[:, : width * step] = np.frombuffer(points.tobytes(), np.uint8).reshape(height, width * step)
    return SimpleNamespace(
        height=height, width=width, point_step=step, row_step=width * step + pad, is_bigendian=False, is_dense=False,
        fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=1) for n, o, d in fields], data=data.reshape(-1),
        header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0), frame_id="lidar"))


def test_ring_values_follow_the_decoders_mask_and_padding(rng: np.random.Generator) -> None:
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"], "formats": ["<f4"] * 4 + ["<u2"],
                   "offsets": [0, 4, 8, 12, 16], "itemsize": 22})
    pts = np.zeros(40, dt)
    pts["x"], pts["y"], pts["z"] = rng.normal(0, 10, (3, 40))
    pts["ring"] = np.arange(40) % 16
    pts["x"][[3, 17]] = np.nan
    pts["intensity"][25] = np.inf
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4)]
    msg = _msg(pts, fields, 22, height=2, pad=6)  # organized, padded rows
    cloud = cloud_from_msg(msg)
    ring = ring_values(msg)
    keep = np.ones(40, bool)
    keep[[3, 17, 25]] = False
    np.testing.assert_array_equal(ring, pts["ring"][keep])
    assert len(ring) == len(cloud)
    # geometry only (no intensity field read): the intensity's inf no longer drops a point
    assert len(ring_values(msg, None)) == len(cloud_from_msg(msg, None)) == 38
    assert ring_values(_msg(pts[["x", "y", "z"]].copy(), fields[:3], 22)) is None


def test_unfitting_clouds_are_refused_in_one_line(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match="only 3 returns"):
        detect_sensor(Cloud(np.full((3, 3), 5.0, np.float32), np.zeros(3, np.float32)))
    n = 40 * 500
    el = np.radians(np.repeat(np.linspace(20.0, -20.0, 40), 500))
    az = rng.uniform(0, 2 * np.pi, n)
    xyz = (20.0 * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)).astype(np.float32)
    cloud = Cloud(xyz, np.full(n, 100.0, np.float32))
    # 40 rings: at least 40 beams, so a 64-beam preset whose other beams saw nothing, but none
    # has 40 beams between +-20 deg
    with pytest.raises(ValueError, match=r"no sensor preset fits the clouds \(40 rings"):
        detect_sensor(cloud, np.repeat(np.arange(40), 500))
    with pytest.raises(ValueError, match=r"no sensor preset has 200 beams"):
        detect_sensor(cloud, np.repeat(np.arange(40), 500) * 5 + 4)
    # 32 rings spread over +-60 deg: no 32-beam preset looks that far up and down
    el = np.radians(np.repeat(np.linspace(60.0, -60.0, 32), 500))
    xyz = (20.0 * np.stack([np.cos(el) * np.cos(az[:len(el)]), np.cos(el) * np.sin(az[:len(el)]), np.sin(el)], 1))
    with pytest.raises(ValueError, match=r"^no sensor preset fits the clouds \(32 rings.*closest: os0_32") as err:
        detect_sensor(Cloud(xyz.astype(np.float32), np.full(len(el), 100.0, np.float32)), np.repeat(np.arange(32), 500))
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="one ring value per point"):
        detect_sensor(cloud, np.zeros(5))


def test_model_fit_rule() -> None:
    nu, ki = SensorConfig.nuscenes(), SensorConfig.kitti()
    assert check_model_fits(nu, nu) is None
    assert check_model_fits(nu, SensorConfig.hdl32e()) is None  # the nuScenes car's sensor at 10 Hz
    assert check_model_fits(ki, SensorConfig.hdl64e()) is None  # KITTI's sensor as its driver publishes it
    for model, cloud in ((nu, SensorConfig.nclt()), (nu, SensorConfig.vlp32c()), (nu, ki), (ki, SensorConfig.pandar64()),
                         (nu, SensorConfig.os1_32())):
        text = check_model_fits(model, cloud)
        assert text is not None and "\n" not in text and cloud.name in text and model.name in text
        assert "mptf train" in text and "model_path" in text and "scan_context" in text


def test_a_model_serves_the_envelope_of_the_sensors_it_was_trained_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """Beams and both edges of the field of view within those trained on (1 deg of slack):
    every trained preset, the PandarXT-32 it never saw, NCLT's HDL-32E and a LiDAR added to
    the datasheet table alone are served in the model's grid; sensors beyond the envelope
    are refused in one line that says what to do."""
    from mptf_ros.sensors.lidar_specs import LIDAR_SPECS, LidarSpec, uniform_beams

    nu = SensorConfig.nuscenes()
    trained = [beam_geometry(SensorConfig.preset(p)) for p in UNIVERSAL_PRESETS]
    for name in (*UNIVERSAL_PRESETS, "pandar_xt32", "nclt"):
        assert check_model_fits(nu, SensorConfig.preset(name), trained, "universal.pt") is None, name
    # a new datasheet LiDAR: Velodyne VLS-128 (128 beams, +15..-25 deg), no training
    monkeypatch.setitem(LIDAR_SPECS, "vls128", LidarSpec("vls128", "Velodyne VLS-128", uniform_beams(15.0, -25.0, 128),
                                                         10.0, 1800, 245.0, 255.0, "velodyne", "datasheet"))
    assert check_model_fits(nu, SensorConfig.from_spec("vls128"), trained, "universal.pt") is None
    outside = (SensorConfig(name="mini8", height=8, fov_up=15.0, fov_down=-15.0),  # fewer beams than any trained
               SensorConfig(name="helios32", height=32, fov_up=15.5, fov_down=-55.5),  # looks further down
               SensorConfig(name="dome", height=128, fov_up=90.0, fov_down=0.0))  # a hemisphere up
    for cloud in outside:
        text = check_model_fits(nu, cloud, trained, "universal.pt")
        assert text is not None and "\n" not in text and text.startswith("model universal.pt was trained for 16-128 beams")
        assert cloud.name in text and "mptf train" in text and "model_path" in text and "scan_context" in text
    # the slack: 1 deg beyond the lowest trained bottom edge is in, 1.5 deg is out
    lowest = min(t["fov_down"] for t in trained)
    assert check_model_fits(nu, SensorConfig(name="a", height=64, fov_up=10.0, fov_down=lowest - 0.9), trained) is None
    assert check_model_fits(nu, SensorConfig(name="b", height=64, fov_up=10.0, fov_down=lowest - 1.5), trained)


REAL_FRAMES = [("kitti", "kitti"), ("nuscenes", "nuscenes"), ("nclt", "nclt"), ("os0_32_bag", "os0_32"),
               ("os2_128_bag", "os2_128")]


def _real_frame(source: str) -> tuple[Cloud, np.ndarray | None, CloudLayout | None]:
    if source.endswith("_bag"):
        path = SHARED_DATA / "ouster" / source
        if not path.exists():
            pytest.skip(f"real Ouster frame {path} not present (../shared/data absent)")
        msg = _first_msg(path)
        return cloud_from_msg(msg, "reflectivity"), ring_values(msg, "reflectivity"), CloudLayout.from_msg(msg)
    return load_scan(real_scan_path(source), source), None, None


#: Which shipped file serves a preset today (the rest: mptf_synthetic.pt, through the presets
#: its validated sidecar lists); None: refused, the field of view outside both files' envelopes.
SHIPPED_FILE_FOR = {"kitti": "mptf_synthetic_kitti.pt", "hdl64e": "mptf_synthetic_kitti.pt", "nclt": None}


@pytest.mark.parametrize(("source", "preset"), REAL_FRAMES)
def test_auto_serves_every_real_scan_with_the_shipped_model(source: str, preset: str, universal_models: Path,
                                                             universal_descriptor, monkeypatch: pytest.MonkeyPatch) -> None:
    """sensor: auto on every real scan of ../shared/data: the preset detected, the one shipped
    model chosen for it and describing it (the tiny universal stand-in; the real shipped file
    too when it records its trained sensors)."""
    from mptf_ros.model import shipped as shipped_module
    from mptf_ros.model.export import ModelFileError

    cloud, rings, layout = _real_frame(source)
    det = detect_sensor(cloud, rings, layout)
    assert det.preset == preset, det
    real = {p.name: p for p in shipped_module.shipped_models()}
    if set(real) == {"mptf_synthetic.pt", "mptf_synthetic_kitti.pt"}:  # the shipped files as they are today
        wanted = SHIPPED_FILE_FOR.get(preset, "mptf_synthetic.pt")
        if wanted is None:
            with pytest.raises(ModelFileError, match="no shipped model fits"):
                shipped_module.shipped_model_for(det.sensor)
        else:
            assert shipped_module.shipped_model_for(det.sensor) == real[wanted]
    monkeypatch.setattr(shipped_module, "_model_folders", lambda: [universal_models])
    assert shipped_module.shipped_model_for(det.sensor) == universal_models / "mptf_synthetic.pt"
    _served(universal_descriptor, det, cloud)
