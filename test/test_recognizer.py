"""PlaceRecognizer: revisits found, keyframe policy, sparse clouds, modes, persistence, config."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.config import RecognizerConfig, config_from_dict, flatten, load_config, parameter_help
from mptf_ros.descriptors import make_descriptor
from mptf_ros.descriptors.base import DescriptorError
from mptf_ros.descriptors.scan_context import ScanContextDescriptor
from mptf_ros.poses import pose_from_xyzrpy
from mptf_ros.recognizer import PlaceRecognizer, RecognizerError
from mptf_ros.sensors.pointcloud import Cloud

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- a tiny drive


def box_world(seed: int = 7, n_boxes: int = 70, half: float = 90.0) -> np.ndarray:
    """Surface points of random boxes (buildings, cars, poles) and a ground plane."""
    rng = np.random.default_rng(seed)
    pts = []
    for _ in range(n_boxes):
        cx, cy = rng.uniform(-half, half, 2)
        w, d, h = rng.uniform(1, 12), rng.uniform(1, 12), rng.uniform(1, 15)
        n = int(25 * (w + d) * h ** 0.5)
        u = rng.uniform(-0.5, 0.5, (n, 3)) * [w, d, h]
        face = rng.integers(0, 2, n)
        u[face == 0, 0] = np.sign(u[face == 0, 0]) * w / 2
        u[face == 1, 1] = np.sign(u[face == 1, 1]) * d / 2
        pts.append(u + [cx, cy, h / 2])
    g = rng.uniform(-half - 60, half + 60, (15_000, 2))
    pts.append(np.column_stack([g, np.zeros(len(g))]))
    return np.concatenate(pts)


def square_drive(laps: int = 2, side: float = 60.0, step: float = 2.0, dt: float = 0.5) -> list[np.ndarray]:
    """LiDAR poses (1.8 m above the ground) along a square driven ``laps`` times."""
    per_side = int(side / step)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2
    poses = []
    for _ in range(laps):
        for c in range(4):
            a, b = corners[c], corners[(c + 1) % 4]
            heading = math.atan2(*(b - a)[::-1])
            for i in range(per_side):
                p = a + (b - a) * i / per_side
                T = np.eye(4)
                T[:2, :2] = [[math.cos(heading), -math.sin(heading)], [math.sin(heading), math.cos(heading)]]
                T[:3, 3] = [p[0], p[1], 1.8]
                poses.append(T)
    return poses


def scan_at(world: np.ndarray, pose: np.ndarray, rng: np.random.Generator, keep: float = 0.5) -> np.ndarray:
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    pick = (np.hypot(local[:, 0], local[:, 1]) < 70) & (rng.random(len(local)) < keep)
    return (local[pick] + rng.normal(0, 0.03, (int(pick.sum()), 3))).astype(np.float32)


def drive_clouds(laps: int = 2, seed: int = 3, dt: float = 0.5, side: float = 60.0,
                 world_seed: int = 7) -> tuple[list[Cloud], list[np.ndarray]]:
    """Clouds (stamps ``dt`` apart from t = 100 s) and LiDAR poses of ``square_drive`` in the
    box world of ``world_seed``."""
    world, rng = box_world(world_seed), np.random.default_rng(seed)
    poses = square_drive(laps, side=side)
    clouds = []
    for i, T in enumerate(poses):
        xyz = scan_at(world, T, rng)
        clouds.append(Cloud(xyz=xyz, intensity=np.full(len(xyz), 50, np.float32), stamp_ns=int((100 + i * dt) * 1e9), frame_id="lidar"))
    return clouds, poses


@pytest.fixture(scope="module")
def drive() -> tuple[list[Cloud], list[np.ndarray]]:
    return drive_clouds()


def sc_recognizer(**kw) -> PlaceRecognizer:  # noqa: ANN003
    """A Scan Context recognizer without verification, from the config (settings as keywords)."""
    kw.setdefault("exclude_recent_s", 20.0)
    kw.setdefault("exclude_recent_frames", 10)
    return PlaceRecognizer.from_config(RecognizerConfig(descriptor="scan_context", verification={"icp": False}, **kw))


# --------------------------------------------------------------------------- behaviour


def test_revisits_are_found_with_yaw(drive) -> None:  # noqa: ANN001
    clouds, poses = drive
    rec = sc_recognizer()
    found = []
    for cloud in clouds:
        found += rec.process(cloud)
    lap = len(clouds) // 2
    assert rec.stats.keyframes == len(clouds) == len(rec.database)
    assert rec.stats.keyframes_with_candidates >= lap // 2
    # the best candidate of every second-lap keyframe lies within 4 m (ids = frame index here)
    best = {}
    for c in found:
        best.setdefault(int(c.query_id), c)
    true = sum(np.linalg.norm(poses[q][:3, 3] - poses[int(c.match_id)][:3, 3]) < 4.0 for q, c in best.items())
    assert true >= 0.9 * len(best)
    assert all(q >= lap - 5 for q in best)  # nothing before the revisit (exclusion windows)
    c = next(c for c in best.values() if c.match_id == c.query_id - lap)
    assert abs(c.yaw) < 0.2  # same heading, and GICP was off: no pose
    assert math.isnan(c.x) and math.isnan(c.fitness)
    assert c.query_stamp == pytest.approx(clouds[int(c.query_id)].stamp_s)
    assert c.match_stamp == pytest.approx(clouds[int(c.match_id)].stamp_s)


def test_sparse_clouds_are_skipped_and_counted(drive) -> None:  # noqa: ANN001
    clouds, _ = drive
    rec = sc_recognizer(min_points=1000)
    sparse = Cloud(xyz=clouds[0].xyz[:999], intensity=clouds[0].intensity[:999], stamp_ns=clouds[0].stamp_ns)
    assert rec.process(sparse) == []
    assert rec.stats.skipped_sparse == 1 and len(rec.database) == 0 and rec.last_keyframe_id is None
    rec.process(clouds[1])
    assert len(rec.database) == 1 and rec.last_keyframe_id == 0


def test_keyframe_policies(drive) -> None:  # noqa: ANN001
    clouds, poses = drive
    rec = sc_recognizer(keyframe_every_n=3)
    for cloud in clouds[:10]:
        rec.process(cloud)
    assert len(rec.database) == 4 and rec.stats.not_keyframe == 6  # clouds 0, 3, 6, 9
    rec = sc_recognizer(keyframe_distance=5.0)
    for cloud, pose in zip(clouds[:20], poses[:20]):
        rec.process(cloud, pose)
    # 2 m apart: 0, 6, 10 ... every third cloud (>= 5 m)
    assert len(rec.database) == 7
    np.testing.assert_allclose(rec.database.pose(1), poses[3])


def test_localization_queries_only_and_saved_numbering_continues(drive, tmp_path: Path) -> None:  # noqa: ANN001
    clouds, poses = drive
    lap = len(clouds) // 2
    rec = sc_recognizer()
    for cloud in clouds[:lap]:
        rec.process(cloud)
    path = rec.save_database(tmp_path / "map.mptfdb")
    cfg = RecognizerConfig(descriptor="scan_context", mode="localization", database_path=str(path),
                           verification={"icp": False})
    loc = PlaceRecognizer.from_config(cfg)
    assert len(loc.database) == lap
    hits = 0
    for i in range(lap, len(clouds), 4):
        # a second session with an overlapping clock: the exclusion windows must not apply
        shifted = Cloud(clouds[i].xyz, clouds[i].intensity, stamp_ns=clouds[i - lap].stamp_ns)
        cands = loc.process(shifted)
        hits += bool(cands) and int(cands[0].match_id) in range(i - lap - 2, i - lap + 3)
    assert len(loc.database) == lap
    assert hits >= 0.8 * len(range(lap, len(clouds), 4))
    mapping = PlaceRecognizer.from_config(cfg.replace(mode="mapping"))
    mapping.process(clouds[lap])
    assert mapping.last_keyframe_id == lap  # numbering continues after the loaded map


def test_gicp_verification_fills_the_pose(drive) -> None:  # noqa: ANN001
    clouds, poses = drive
    cfg = RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0, exclude_recent_frames=10)
    rec = PlaceRecognizer.from_config(cfg)
    assert rec.verifier is not None
    lap = len(clouds) // 2
    out = []
    for cloud in clouds[: lap + 12]:
        out += rec.process(cloud)
    good = [c for c in out if c.query_id - c.match_id == lap]
    assert good, "no verified revisit"
    c = good[0]
    assert 0.3 <= c.fitness <= 1.0
    T_true = np.linalg.inv(poses[int(c.match_id)]) @ poses[int(c.query_id)]
    T = c.transform()
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.5
    assert abs(c.yaw - math.atan2(T_true[1, 0], T_true[0, 0])) < 0.05


def test_bad_settings_are_refused(tmp_path: Path) -> None:
    from mptf_ros.database import DescriptorDatabase

    descriptor = ScanContextDescriptor()
    empty = DescriptorDatabase(descriptor.dim, descriptor=descriptor.name)
    with pytest.raises(RecognizerError, match="localization"):
        PlaceRecognizer(descriptor, empty, mode="localization")
    with pytest.raises(RecognizerError, match="mode"):
        PlaceRecognizer(descriptor, empty, mode="slam")
    with pytest.raises(ValueError, match="localization"):
        sc_recognizer(mode="localization")  # the same through the config: no map to localise in
    with pytest.raises(ValueError, match="mode must be one of mapping, localization"):
        sc_recognizer(mode="slam")
    with pytest.raises(ValueError, match="descriptor"):
        RecognizerConfig(descriptor="pointnetvlad")
    with pytest.raises(ValueError, match="unknown"):
        config_from_dict({"top_kk": 3})
    with pytest.raises(ValueError, match="top_k must be an integer"):
        config_from_dict({"top_k": "3"})
    with pytest.raises(ValueError, match="lidar_to_base"):
        RecognizerConfig(lidar_to_base=[0.0, 1.0])
    with pytest.raises(DescriptorError, match="not found"):
        make_descriptor(RecognizerConfig(model_path=str(tmp_path / "none.pt")))
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a model")
    with pytest.raises(DescriptorError, match="cannot load model"):
        make_descriptor(RecognizerConfig(model_path=str(broken)))


def test_mptf_backend_with_a_tiny_exported_model(drive, tmp_path: Path) -> None:  # noqa: ANN001
    pytest.importorskip("torch")
    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript
    from mptf_ros.sensors.sensor_config import SensorConfig

    path = tmp_path / "tiny.pt"
    export_torchscript(MPTFNet(ModelConfig.small()).eval(), path, SensorConfig.nuscenes())
    cfg = RecognizerConfig(descriptor="mptf", model_path=str(path), device="cpu", exclude_recent_s=1.0,
                           exclude_recent_frames=0, distance_threshold=2.5, verification={"icp": False})
    rec = PlaceRecognizer.from_config(cfg)
    assert rec.descriptor.dim == 256 and len(rec.descriptor.model_sha256) == 64
    clouds, _ = drive
    rec.process(clouds[0])
    cands = rec.process(Cloud(clouds[0].xyz, clouds[0].intensity, stamp_ns=clouds[0].stamp_ns + 5_000_000_000))
    assert len(cands) == 1 and cands[0].distance < 1e-3 and abs(cands[0].yaw) < 0.02
    with pytest.raises(DescriptorError, match="kitti"):
        make_descriptor(cfg.replace(sensor="kitti"))


def test_the_yaml_holds_every_setting_with_its_default_and_a_comment() -> None:
    """Every setting with a comment above it; a setting whose default depends on the mode is
    there commented out, so the file brings the defaults of the mode it is used with."""
    from mptf_ros.config import mode_dependent

    yaml_path = REPO / "config" / "place_recognizer.yaml"
    assert load_config(yaml_path) == RecognizerConfig()
    assert load_config(yaml_path, mode="localization") == load_config(mode="localization")
    text = yaml_path.read_text()
    by_mode = mode_dependent()
    for name in flatten(RecognizerConfig()):
        leaf = name.split(".")[-1]
        key = f"# {leaf}:" if name in by_mode else f"{leaf}:"
        line = next((ln for ln in text.splitlines() if ln.strip().startswith(key)), None)
        assert line is not None, f"{name} missing from {yaml_path.name}"
        idx = text.splitlines().index(line)
        assert text.splitlines()[idx - 1].strip().startswith("#"), f"{name} has no comment above it"
    assert set(parameter_help()) == set(flatten(RecognizerConfig()))


def test_shipped_model_is_looked_up_in_the_checkout_first() -> None:
    from mptf_ros.model.shipped import SHIPPED_MODEL_NAME, shipped_model_path

    path = shipped_model_path()
    assert path.name == SHIPPED_MODEL_NAME
    if (REPO / "models" / SHIPPED_MODEL_NAME).is_file():
        assert path == REPO / "models" / SHIPPED_MODEL_NAME
    else:  # not shipped yet: the default descriptor fails with one clear line
        assert path.parent == REPO / "models"
        with pytest.raises(DescriptorError, match="shipped model .* is not installed"):
            make_descriptor(RecognizerConfig())


def test_degenerate_clouds_are_skipped_never_inserted_nor_queried(drive) -> None:  # noqa: ANN001
    from test_gate import degenerate_clouds

    clouds, _ = drive
    rec = sc_recognizer()
    kinds = list(degenerate_clouds().values())
    inserted = []
    for i, cloud in enumerate(clouds):
        if i % 5 == 4:  # every fifth cloud is degenerate: a covered sensor, zeros, out of range
            bad = kinds[(i // 5) % 3]
            bad = Cloud(bad.xyz, bad.intensity, stamp_ns=cloud.stamp_ns)
            assert rec.describe(bad) is None and rec.last_keyframe_id is None
            assert rec.last_gate is not None and not rec.last_gate.passed
            continue
        kf = rec.describe(cloud)
        assert kf is not None
        inserted.append(kf.id)
        rec.verify(kf)
    n_bad = len(range(4, len(clouds), 5))
    assert rec.stats.skipped_degenerate + rec.stats.skipped_sparse == n_bad
    assert rec.stats.skipped_degenerate == sum(1 for i in range(4, len(clouds), 5) if (i // 5) % 3 == 0)
    assert len(rec.database) == len(inserted) == rec.stats.keyframes


def test_process_is_describe_then_verify(drive) -> None:  # noqa: ANN001
    clouds, _ = drive
    cfg = RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0, exclude_recent_frames=10)
    a, b = PlaceRecognizer.from_config(cfg), PlaceRecognizer.from_config(cfg)
    found = 0
    for cloud in clouds[: len(clouds) // 2 + 24]:  # the first lap and the start of its revisit
        kf = b.describe(cloud)
        out = [vars(c) for c in a.process(cloud)]
        assert out == [vars(c) for c in b.verify(kf)]
        found += len(out)
    assert found, "no candidate: nothing compared"


def test_a_loaded_map_follows_the_config(drive, tmp_path: Path) -> None:  # noqa: ANN001
    clouds, _ = drive
    rec = sc_recognizer(exclude_recent_s=30.0, exclude_recent_frames=50)
    for cloud in clouds[:40]:
        rec.process(cloud)
    path = rec.save_database(tmp_path / "map.mptfdb")
    said: list[str] = []
    cfg = RecognizerConfig(descriptor="scan_context", database_path=str(path), exclude_recent_s=5.0,
                           exclude_recent_frames=3, index="hnsw", verification={"icp": False})
    loaded = PlaceRecognizer.from_config(cfg, log=said.append)
    db = loaded.database
    assert (db.exclude_recent_s, db.exclude_recent_frames, db.index_type) == (5.0, 3, "hnsw")
    assert len(db) == 40 and db.keyframe_ids.tolist() == list(range(40))
    np.testing.assert_array_equal(db.descriptors(), rec.database.descriptors())
    assert len(said) == 3 and all(str(path) in line for line in said)
    loaded.save_database(path)
    from mptf_ros.database import read_header

    assert read_header(path)["index"] == "hnsw"


def _map_of_first_lap(clouds: list[Cloud], poses: list[np.ndarray], tmp_path: Path) -> Path:
    """A Scan Context map (keyframe poses and clouds) of ``clouds``, saved under ``tmp_path``."""
    mapper = PlaceRecognizer.from_config(RecognizerConfig(descriptor="scan_context", exclude_recent_s=20.0,
                                                          exclude_recent_frames=10))
    for cloud, pose in zip(clouds, poses):
        mapper.process(cloud, pose)
    path = mapper.save_database(tmp_path / "map.mptfdb")
    mapper.close()
    return path


def test_the_pose_is_carried_forward_by_odometry_or_at_the_last_velocity() -> None:
    from mptf_ros.poses import invert
    from mptf_ros.recognizer import TRACK_KEYFRAMES, TRACK_ODOM_KEYFRAMES, LocalisationFix, predicted_lidar_pose

    map_from_odom = pose_from_xyzrpy([12.0, -5.0, 0.3, 0.0, 0.0, 2.1])
    odom = [pose_from_xyzrpy([2.0 * k, 0.4 * k * k, 0.0, 0.0, 0.0, 0.15 * k]) for k in range(4)]
    fix = LocalisationFix(10, 100.0, map_from_odom @ odom[0], odom[0])
    np.testing.assert_allclose(predicted_lidar_pose([fix], 13, 101.5, odom[3]), map_from_odom @ odom[3], atol=1e-9)
    # Without odometry: a constant turn and speed are carried on exactly, whatever the map frame.
    step = pose_from_xyzrpy([1.5, 0.2, 0.0, 0.0, 0.0, 0.1])
    a = map_from_odom
    b = a @ step
    fixes = [LocalisationFix(10, 100.0, a, None), LocalisationFix(11, 100.5, b, None)]
    np.testing.assert_allclose(predicted_lidar_pose(fixes, 12, 101.0, None), b @ step, atol=1e-9)
    np.testing.assert_allclose(predicted_lidar_pose(fixes, 13, 101.5, odom[1]), b @ step @ step, atol=1e-9)
    half = predicted_lidar_pose(fixes, 12, 100.75, None)  # half a step: on the same arc
    np.testing.assert_allclose(half @ invert(b) @ half, b @ step, atol=1e-9)
    np.testing.assert_allclose(predicted_lidar_pose(fixes[1:], 12, 101.0, None), b)  # one fix: where it was
    assert predicted_lidar_pose(fixes, 11 + TRACK_KEYFRAMES + 1, 110.0, None) is None  # too long ago: lost
    # Odometry carries the pose on much further than a velocity guess.
    assert predicted_lidar_pose([fix], 10 + TRACK_ODOM_KEYFRAMES, 130.0, odom[3]) is not None
    assert predicted_lidar_pose([fix], 10 + TRACK_ODOM_KEYFRAMES + 1, 130.0, odom[3]) is None
    assert predicted_lidar_pose([], 0, 0.0, None) is None


def test_localised_the_map_keyframe_at_the_predicted_pose_is_checked_first_and_few(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """With odometry, a localised robot's next pose is predicted: the map keyframe nearest to it
    is checked first (added when the descriptor did not propose it), with the prediction as
    its GICP start, and at most tracked_candidates matches are checked; lost, every one. The
    fixes are right and come even under a descriptor threshold that lets few matches through."""
    from mptf_ros.recognizer import TRACK_KEYFRAMES, TRACK_NEAREST_M

    clouds, poses = drive
    lap = len(clouds) // 2
    path = _map_of_first_lap(clouds[:lap], poses[:lap], tmp_path)
    cfg = RecognizerConfig(descriptor="scan_context", mode="localization", database_path=str(path), top_k=8,
                           distance_threshold=0.03, verification={"max_candidates": 8, "tracked_candidates": 2})
    loc = PlaceRecognizer.from_config(cfg)
    ids = [int(k) for k in loc.database.keyframe_ids]
    map_xy = np.array([loc.database.pose(k)[:2, 3] for k in ids])
    try:
        last_fix, tracked, lost, fixes = None, 0, 0, 0
        for i in range(lap, len(clouds)):
            shifted = Cloud(clouds[i].xyz, clouds[i].intensity, stamp_ns=clouds[i - lap].stamp_ns)
            kf = loc.describe(shifted, poses[i])
            described = list(kf.matches)
            out = loc.verify(kf)
            if last_fix is not None and kf.id - last_fix <= TRACK_KEYFRAMES:
                tracked += 1
                d = np.hypot(*(map_xy - poses[i][:2, 3]).T)
                nearest = int(np.argmin(d))
                assert len(kf.matches) <= 2
                if d[nearest] <= TRACK_NEAREST_M - 0.5 and np.partition(d, 1)[1] > d[nearest] + 0.5:
                    assert int(kf.matches[0][0].keyframe_id) == ids[nearest], (i, d[nearest])
            else:
                lost += 1
                assert kf.matches == described  # lost: every match, in the descriptor's order
            if out and math.isfinite(out[0].x):
                fixes += 1
                last_fix = kf.id
                at = loc.database.pose(out[0].match_id)
                true = np.linalg.inv(at) @ poses[i]
                assert np.linalg.norm(at[:2, 3] - poses[i][:2, 3]) < 9.0
                assert np.linalg.norm(out[0].transform()[:3, 3] - true[:3, 3]) < 0.3
        assert tracked >= lap * 3 // 4, (tracked, lost)
        assert loc.stats.tracked_matches > 0, "the descriptor proposed every nearest keyframe: the threshold is too loose"
        assert fixes >= lap * 3 // 4, fixes
    finally:
        loc.close()


# --------------------------------------------------------------------------- one model, every sensor


def _universal_cfg(universal_models: Path, **kw) -> RecognizerConfig:  # noqa: ANN003
    pytest.importorskip("torch")
    base = dict(descriptor="mptf", model_path=str(universal_models / "mptf_synthetic.pt"), device="cpu", cpu_threads=1,
                exclude_recent_s=20.0, exclude_recent_frames=10, verification={"icp": False})
    return RecognizerConfig(**{**base, **kw})


def test_every_sensor_is_seen_in_the_models_grid_with_its_own_intensity_units(universal_models: Path, drive) -> None:  # noqa: ANN001
    """KITTI's reflectance (0..1) reads as the HDL-64E driver's 0..255 does: the views are the
    model's 32 rows either way, and a recognizer built before the clouds told the sensor (the
    node with sensor: auto) takes the units when told, or refuses a sensor outside the model's
    envelope in one line."""
    from mptf_ros.sensors.sensor_config import SensorConfig

    clouds, _ = drive
    c = clouds[0]
    unit = np.random.default_rng(0).random(len(c.xyz)).astype(np.float32)
    kitti = make_descriptor(_universal_cfg(universal_models, sensor="kitti"))
    hdl = make_descriptor(_universal_cfg(universal_models, sensor="hdl64e"))
    assert kitti.sensor.height == 32 and kitti.sensor.intensity_max == 1.0 and hdl.sensor.intensity_max == 255.0
    riv, _, _ = kitti.project(Cloud(c.xyz, unit, c.stamp_ns))
    assert riv[1].max() > 0.9  # not KITTI's reflectance divided by 255
    np.testing.assert_allclose(kitti.describe(Cloud(c.xyz, unit, c.stamp_ns))[0],
                               hdl.describe(Cloud(c.xyz, unit * 255.0, c.stamp_ns))[0], atol=1e-5)
    rec = PlaceRecognizer.from_config(_universal_cfg(universal_models))  # sensor: auto, built before any cloud
    assert rec.descriptor.input_sensor is None and rec.database.sensor == ""
    rec.use_sensor(SensorConfig.kitti())
    assert rec.descriptor.input_sensor == SensorConfig.kitti() and rec.descriptor.sensor.intensity_max == 1.0
    assert rec.database.sensor == "kitti"
    with pytest.raises(DescriptorError, match=r"^model mptf_synthetic.pt was trained for .*sensor dome.*mptf train"):
        rec.use_sensor(SensorConfig(name="dome", height=128, fov_up=90.0, fov_down=0.0))


def test_a_map_of_one_sensor_localises_another_with_the_same_model(universal_models: Path, drive, tmp_path: Path) -> None:  # noqa: ANN001
    """A map made with the HDL-32E preset is loaded for OS1-64 clouds with one line saying so
    (the map's sensor is not checked, its model is) and localises them; a map of another
    model is still refused."""
    pytest.importorskip("torch")
    from mptf_ros.database import DatabaseError
    from mptf_ros.model import ModelConfig, MPTFNet, export_torchscript
    from mptf_ros.sensors.sensor_config import SensorConfig

    clouds, _ = drive
    lap = len(clouds) // 2
    path = tmp_path / "map.mptfdb"
    rec = PlaceRecognizer.from_config(_universal_cfg(universal_models, sensor="hdl32e"))
    for cloud in clouds[:lap]:
        rec.process(cloud)
    rec.save_database(path)
    said: list[str] = []
    loc_cfg = _universal_cfg(universal_models, sensor="os1_64", mode="localization", database_path=str(path))
    loc = PlaceRecognizer.from_config(loc_cfg, log=said.append)
    assert len(loc.database) == lap and loc.database.sensor == "hdl32e"
    assert said == [f"{path}: the map was made with sensor hdl32e, these clouds come from os1_64: the same model "
                    "describes both, so the map serves them"]
    same: list[str] = []
    PlaceRecognizer.from_config(loc_cfg.replace(sensor="hdl32e"), log=same.append)
    assert same == []
    cands = loc.process(Cloud(clouds[lap + 3].xyz, clouds[lap + 3].intensity, clouds[3].stamp_ns))
    assert cands and int(cands[0].match_id) in range(1, 6)
    # the pre-built recognizer of the node: told the sensor after loading, the same one line
    told: list[str] = []
    pre = PlaceRecognizer.from_config(loc_cfg.replace(sensor="auto"))
    pre.use_sensor(SensorConfig.os1_64(), told.append)
    assert told == said and pre.database.sensor == "hdl32e"
    other = tmp_path / "other.pt"
    export_torchscript(MPTFNet(ModelConfig.small()).eval(), other, SensorConfig.nuscenes(),
                       trained_sensors=[SensorConfig.hdl32e(), SensorConfig.os1_64()])
    with pytest.raises(DatabaseError, match="made by another model"):
        PlaceRecognizer.from_config(loc_cfg.replace(model_path=str(other)))


def test_a_scan_context_map_of_another_sensor_is_said_in_one_line(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """A Scan Context map made with --sensor kitti and loaded for nuScenes clouds used to be
    accepted without a word: now one line names both sensors (the same sensor: nothing)."""
    clouds, _ = drive
    path = tmp_path / "map.mptfdb"
    rec = sc_recognizer(sensor="kitti")
    for cloud in clouds[:20]:
        rec.process(cloud)
    rec.save_database(path)
    said: list[str] = []
    cfg = RecognizerConfig(descriptor="scan_context", sensor="nuscenes", mode="localization", database_path=str(path),
                           exclude_recent_s=20.0, exclude_recent_frames=10, verification={"icp": False})
    PlaceRecognizer.from_config(cfg, log=said.append)
    assert said == [f"{path}: the map was made with sensor kitti, these clouds come from nuscenes: scan_context "
                    "describes both, so the map serves them"]
    same: list[str] = []
    PlaceRecognizer.from_config(cfg.replace(sensor="kitti"), log=same.append)
    assert same == []


def test_an_initial_pose_starts_the_tracking_where_the_descriptor_finds_nothing(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """A descriptor threshold no match passes: lost, nothing is ever published; told where the
    robot starts (seed_pose, as from /initialpose) and given odometry, it tracks the second lap
    with every pose right."""
    clouds, poses = drive
    lap = len(clouds) // 2
    path = _map_of_first_lap(clouds[:lap], poses[:lap], tmp_path)
    cfg = RecognizerConfig(descriptor="scan_context", mode="localization", database_path=str(path),
                           distance_threshold=1e-6)
    odom_from_map = pose_from_xyzrpy([30.0, -12.0, 0.0, 0.0, 0.0, 1.2])  # the odometry has a frame of its own
    for seeded in (False, True):
        loc = PlaceRecognizer.from_config(cfg)
        try:
            if seeded:
                loc.seed_pose(poses[lap], clouds[0].stamp_s - 0.5, odom_from_map @ poses[lap])
            fixes = 0
            for i in range(lap, len(clouds)):
                shifted = Cloud(clouds[i].xyz, clouds[i].intensity, stamp_ns=clouds[i - lap].stamp_ns)
                for c in loc.process(shifted, odom_from_map @ poses[i]):
                    at = loc.database.pose(c.match_id)
                    assert np.linalg.norm(c.transform()[:3, 3] - (np.linalg.inv(at) @ poses[i])[:3, 3]) < 0.3
                    fixes += 1
            if seeded:
                assert fixes >= lap * 9 // 10 and loc.stats.initial_poses == 1, fixes
            else:
                assert fixes == 0
        finally:
            loc.close()
    mapping = PlaceRecognizer.from_config(RecognizerConfig(descriptor="scan_context", verification={"icp": False}))
    with pytest.raises(RecognizerError, match="localization"):
        mapping.seed_pose(np.eye(4), 0.0)
    loc = PlaceRecognizer.from_config(cfg)
    with pytest.raises(RecognizerError, match="finite"):
        loc.seed_pose(np.full((4, 4), np.nan), 0.0)
    loc.close()


def test_a_map_of_another_sensor_is_verified_with_the_fitness_both_ways(drive, tmp_path: Path) -> None:  # noqa: ANN001
    """... and matched under the wider cross-sensor threshold when the config leaves it at
    the default and a verifier checks every match."""
    from mptf_ros.recognizer import CROSS_SENSOR_THRESHOLD_SCALE, LOCALIZATION_THRESHOLD_SCALE

    clouds, _ = drive
    path = tmp_path / "map.mptfdb"
    mapper = PlaceRecognizer.from_config(RecognizerConfig(descriptor="scan_context", sensor="kitti", database_path=str(path),
                                                          exclude_recent_s=20.0, exclude_recent_frames=10))
    for cloud in clouds[:12]:
        mapper.process(cloud)
    mapper.save_database(path)
    mapper.close()
    cfg = RecognizerConfig(descriptor="scan_context", sensor="nuscenes", mode="localization", database_path=str(path))
    default = 0.2  # Scan Context's
    for sensor, both, scale in (("nuscenes", True, CROSS_SENSOR_THRESHOLD_SCALE), ("kitti", False, LOCALIZATION_THRESHOLD_SCALE)):
        loc = PlaceRecognizer.from_config(cfg.replace(sensor=sensor))
        try:
            assert loc.verifier.fitness_both_ways is both, sensor
            assert loc.distance_threshold == pytest.approx(default * scale), sensor
        finally:
            loc.close()
    # sensor: auto learns the sensor from the first clouds, after the start line printed the
    # threshold: the widening is told in a line of its own
    from mptf_ros.sensors.sensor_config import SensorConfig

    loc, lines = PlaceRecognizer.from_config(cfg.replace(sensor="kitti")), []
    try:
        loc.use_sensor(SensorConfig.preset("kitti"), log=lines.append)
        assert lines == [] and loc.distance_threshold == pytest.approx(default * LOCALIZATION_THRESHOLD_SCALE)
        loc.use_sensor(SensorConfig.preset("nuscenes"), log=lines.append)
        assert loc.distance_threshold == pytest.approx(default * CROSS_SENSOR_THRESHOLD_SCALE)
        assert any(f"match threshold {default * CROSS_SENSOR_THRESHOLD_SCALE:g}" in line for line in lines), lines
    finally:
        loc.close()
    # a threshold the user set, or matches nothing verifies, stay as they are
    for other, expected in ((cfg.replace(distance_threshold=0.15), 0.15),
                            (cfg.replace(verification={"icp": False}), default * LOCALIZATION_THRESHOLD_SCALE)):
        loc = PlaceRecognizer.from_config(other)
        try:
            assert loc.distance_threshold == pytest.approx(expected)
        finally:
            loc.close()
