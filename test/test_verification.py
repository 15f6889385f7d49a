"""Verification: yaw from azimuth signatures (real scans, rotated) and GICP on real KITTI frames."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA, real_scan_path

from mptf_ros.descriptors.projection import rotate_z
from mptf_ros.descriptors.signature import azimuth_signature, yaw_from_signatures
from mptf_ros.poses import yaw_matrix
from mptf_ros.sensors.pointcloud import load_scan
from mptf_ros.sensors.sensor_config import SensorConfig
from mptf_ros.verification import VerificationError, Verifier, refine, relative_yaw

KITTI = SHARED_DATA / "kitti00"
PRESETS = {"kitti": SensorConfig.kitti(), "nuscenes": SensorConfig.nuscenes(), "nclt": SensorConfig.nclt()}



def verify(verifier: Verifier, query: int | np.ndarray, match_id: int, yaw0: float = 0.0):  # noqa: ANN201
    """Register ``query`` (a stored keyframe id or raw points) onto stored keyframe ``match_id``."""
    if isinstance(query, (int, np.integer)):
        prepared = verifier.prepared(int(query))
    else:
        prepared = verifier.prepare(verifier.downsample(query))
    return verifier.check(prepared, match_id, yaw0)

def _angle_error(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def _kitti_lidar_pose(frame: int) -> np.ndarray:
    """LiDAR pose of KITTI 00 frame ``frame``: inv(Tr) @ P @ Tr."""
    poses = KITTI / "poses.txt"
    if not poses.exists():
        pytest.skip(f"{poses} not present (../shared/data absent)")
    P = np.eye(4)
    P[:3] = np.loadtxt(poses, skiprows=frame, max_rows=1).reshape(3, 4)
    line = next(line for line in (KITTI / "calib.txt").read_text().splitlines() if line.startswith("Tr:"))
    Tr = np.eye(4)
    Tr[:3] = np.array(line.split()[1:], dtype=float).reshape(3, 4)
    return np.linalg.inv(Tr) @ P @ Tr


def _kitti_frame(frame: int) -> np.ndarray:
    path = KITTI / "velodyne" / f"{frame:06d}.bin"
    if not path.exists():
        pytest.skip(f"{path} not present (../shared/data absent)")
    return load_scan(path, "kitti").xyz


def _rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    E = np.linalg.inv(T_gt) @ T_est
    return math.degrees(math.acos(np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


# ---------------------------------------------------------------- signatures and yaw


def test_yaw_sign_on_an_asymmetric_synthetic_cloud(rng: np.random.Generator) -> None:
    # A wall along +x and a single pole at +y: any sign error shows as a 2*theta error.
    wall = np.column_stack([np.full(400, 20.0), rng.uniform(-5, 5, 400), rng.uniform(-1, 2, 400)])
    pole = np.column_stack([rng.normal(0, 0.1, 100), 8 + rng.normal(0, 0.1, 100), rng.uniform(-1, 2, 100)])
    xyz = np.vstack([wall, pole]).astype(np.float32)
    cfg = SensorConfig.kitti()
    for theta in (0.3, -1.0, 2.5):
        est = relative_yaw(xyz, rotate_z(xyz, theta), cfg)
        assert _angle_error(est, theta) < math.radians(1.0), (theta, est)


def test_fft_correlation_matches_a_plain_loop(rng: np.random.Generator) -> None:
    w = 96
    sig_query = rng.integers(0, 256, w).astype(np.uint8)
    for shift in (0, 1, 17, 50, 95):
        sig_match = np.roll(sig_query, -shift)  # sig_match[u] = sig_query[u + shift]
        q = sig_query - sig_query.mean()
        m = sig_match - sig_match.mean()
        loop = [sum(m[u] * q[(u + k) % w] for u in range(w)) for k in range(w)]
        best = int(np.argmax(loop))
        assert best == shift
        est = yaw_from_signatures(sig_query, sig_match)
        expected = (best * 2 * math.pi / w + math.pi) % (2 * math.pi) - math.pi
        assert _angle_error(est, expected) < 1e-9


def test_subbin_peak_interpolation(rng: np.random.Generator) -> None:
    # A smooth periodic profile shifted by a fractional number of columns.
    w = 360
    u = np.arange(w)
    profile = lambda x: 100 + 60 * np.sin(2 * np.pi * x / w) + 40 * np.cos(6 * np.pi * x / w + 0.3)  # noqa: E731
    shift = 12.4
    est = yaw_from_signatures(profile(u), profile(u + shift))
    assert abs(est - shift * 2 * math.pi / w) < 0.15 * 2 * math.pi / w


@pytest.mark.parametrize("fmt", ["kitti", "nuscenes", "nclt"])
def test_yaw_of_real_scans_rotated_by_arbitrary_angles(fmt: str) -> None:
    cfg = PRESETS[fmt]
    xyz = load_scan(real_scan_path(fmt), fmt).xyz
    thetas = np.random.default_rng(7).uniform(-math.pi, math.pi, 12)
    for width, limit_deg in ((1056, 1.0), (528, 1.0)):
        sig_query = azimuth_signature(xyz, cfg, width)
        assert sig_query.shape == (width,) and sig_query.dtype == np.uint8
        errors = [
            math.degrees(_angle_error(yaw_from_signatures(sig_query, azimuth_signature(rotate_z(xyz, t), cfg, width)), t))
            for t in thetas
        ]
        assert np.median(errors) < limit_deg, (width, errors)
        assert np.max(errors) < 2.0, (width, errors)
    # relative_yaw is the same computation at cfg.width.
    assert _angle_error(relative_yaw(xyz, rotate_z(xyz, thetas[0]), cfg), thetas[0]) < math.radians(1.0)


@pytest.mark.parametrize("fmt", ["kitti", "nuscenes", "nclt"])
def test_scan_context_sector_shift_gives_yaw_within_one_sector(fmt: str) -> None:
    from mptf_ros.descriptors import scan_context as sc

    xyz = load_scan(real_scan_path(fmt), fmt).xyz
    cfg = sc.ScanContextConfig()
    sector = 2 * math.pi / cfg.num_sectors
    desc_query = sc.scan_context(xyz, cfg)
    errors = []
    for t in np.random.default_rng(3).uniform(-math.pi, math.pi, 12):
        _, shift = sc.sc_distance(desc_query, sc.scan_context(rotate_z(xyz, t), cfg))
        errors.append(_angle_error(sc.shift_to_yaw(shift, cfg.num_sectors), t))
    assert np.median(errors) <= sector, [math.degrees(e) for e in errors]
    assert np.max(errors) <= 1.5 * sector, [math.degrees(e) for e in errors]


def test_signature_rejects_bad_input() -> None:
    cfg = SensorConfig.kitti()
    with pytest.raises(ValueError, match="points"):
        azimuth_signature(np.zeros((10, 2)), cfg)
    with pytest.raises(ValueError, match="width"):
        azimuth_signature(np.zeros((10, 3)), cfg, width=0)
    with pytest.raises(ValueError, match="same length"):
        yaw_from_signatures(np.zeros(10), np.zeros(12))


# ---------------------------------------------------------------- GICP


def test_refine_kitti_frames_0_and_5_against_ground_truth() -> None:
    query, match = _kitti_frame(0), _kitti_frame(5)
    T_gt = np.linalg.inv(_kitti_lidar_pose(5)) @ _kitti_lidar_pose(0)  # T_match_query
    yaw0 = relative_yaw(query, match, SensorConfig.kitti())
    assert _angle_error(yaw0, math.atan2(T_gt[1, 0], T_gt[0, 0])) < math.radians(2.0)
    T, fitness = refine(query, match, yaw0)
    assert np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) < 1.0
    assert _rotation_error_deg(T, T_gt) < 1.0
    assert fitness >= Verifier().min_fitness
    # The wrong pair, a KITTI scan against the nuScenes scan, fails the fitness test.
    wrong = load_scan(real_scan_path("nuscenes"), "nuscenes").xyz
    verifier = Verifier()
    verifier.add_cloud(0, wrong)
    result = verify(verifier, query, 0, relative_yaw(query, wrong, SensorConfig.kitti()))
    assert not result.accepted and result.fitness < 0.5 * fitness


def test_translation_search_registers_a_pair_8_metres_apart() -> None:
    query, match = _kitti_frame(5), _kitti_frame(15)
    T_gt = np.linalg.inv(_kitti_lidar_pose(15)) @ _kitti_lidar_pose(5)
    assert np.linalg.norm(T_gt[:3, 3]) > 8.0
    yaw0 = relative_yaw(query, match, SensorConfig.kitti())
    # From zero translation the coarse level (3x voxels) may reach it or stop short; stopped
    # short, the fitness test rejects it rather than accept a wrong pose.
    plain = Verifier()
    plain.add_cloud(15, match)
    result = verify(plain, query, 15, yaw0)
    if result.accepted:
        assert np.linalg.norm(result.T[:3, 3] - T_gt[:3, 3]) < 1.0
        assert _rotation_error_deg(result.T, T_gt) < 2.0
    searching = Verifier(search_radius=8.0)
    searching.add_cloud(15, match)
    result = verify(searching, query, 15, yaw0)
    assert result.accepted
    assert np.linalg.norm(result.T[:3, 3] - T_gt[:3, 3]) < 1.0
    assert _rotation_error_deg(result.T, T_gt) < 2.0


def test_fitness_matches_a_brute_force_count(rng: np.random.Generator) -> None:
    verifier = Verifier(voxel_size=0.3, inlier_distance=0.4, min_range=0.0)
    # A box-shaped room: walls and floor, well conditioned for GICP.
    n = 1500
    floor = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-6, 6, n), np.zeros(n)])
    wall_x = np.column_stack([np.full(n, 8.0), rng.uniform(-6, 6, n), rng.uniform(0, 3, n)])
    wall_y = np.column_stack([rng.uniform(-8, 8, n), np.full(n, 6.0), rng.uniform(0, 3, n)])
    pole = np.column_stack([rng.normal(-3, 0.05, n // 5), rng.normal(2, 0.05, n // 5), rng.uniform(0, 3, n // 5)])
    match = np.vstack([floor, wall_x, wall_y, pole])
    T_true = yaw_matrix(0.2)
    T_true[:3, 3] = [0.3, -0.2, 0.0]
    query = (match - T_true[:3, 3]) @ T_true[:3, :3]  # match = T_true applied to query
    query = query[rng.random(len(query)) < 0.7]  # partial overlap
    q_down, m_down = verifier.downsample(query), verifier.downsample(match)
    T, fitness = verifier.register(q_down, m_down, 0.15)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.1
    moved = q_down.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    d2 = ((moved[:, None, :] - m_down[None, :, :].astype(np.float64)) ** 2).sum(-1).min(axis=1)
    assert fitness == pytest.approx(np.mean(d2 <= 0.4**2), abs=1e-12)
    assert fitness > 0.9


def test_verifier_spills_clouds_to_disk_beyond_its_cap(tmp_path: Path, rng: np.random.Generator) -> None:
    verifier = Verifier(max_clouds_in_memory=2, cache_root=tmp_path / "cache", voxel_size=0.5)
    clouds = {k: rng.uniform(-20, 20, (3000, 3)).astype(np.float32) for k in range(5)}
    for k, xyz in clouds.items():
        verifier.add_cloud(k, xyz)
    assert len(verifier) == 5 and verifier.in_memory == 2
    assert len(list((tmp_path / "cache").glob("*/*.npy"))) == 3
    for k, xyz in clouds.items():
        np.testing.assert_array_equal(verifier.cloud(k), verifier.downsample(xyz))
    assert verifier.in_memory == 2 and len(verifier) == 5
    result = verify(verifier, 0, 0, 0.0)  # a cloud against itself
    assert result.accepted and result.fitness == 1.0 and np.allclose(result.T, np.eye(4), atol=1e-6)
    with pytest.raises(VerificationError, match="keyframe 99"):
        verifier.cloud(99)
    verifier.close()
    assert not list((tmp_path / "cache").glob("*/*.npy"))


def test_verifier_from_config_and_bad_settings() -> None:
    from mptf_ros.config import config_from_dict

    cfg = config_from_dict({"verification": {"inlier_distance": 0.8, "min_fitness": 0.3, "voxel_size": 1.0}})
    v = Verifier.from_config(cfg.verification, SensorConfig.kitti())
    assert (v.inlier_distance, v.min_fitness, v.voxel_size) == (0.8, 0.3, 1.0)
    with pytest.raises(ValueError, match="unknown verification settings"):
        config_from_dict({"verification": {"inlier": 1.0}})
    with pytest.raises(ValueError, match="min_fitness"):
        Verifier(min_fitness=1.5)
    with pytest.raises(ValueError, match="yaw0"):
        Verifier().register(np.zeros((20, 3)), np.zeros((20, 3)), float("nan"))


def _corridor(rng: np.random.Generator, length: float = 60.0, n: int = 4000) -> np.ndarray:
    """Two parallel walls and a floor along x: nothing pins a shift along the corridor."""
    x = rng.uniform(-length / 2, length / 2, (3, n))
    walls = [np.column_stack([x[0], np.full(n, -4.0), rng.uniform(0, 4, n)]),
             np.column_stack([x[1], np.full(n, 4.0), rng.uniform(0, 4, n)]),
             np.column_stack([x[2], rng.uniform(-4, 4, n), np.full(n, -1.8)])]
    return np.vstack(walls) + rng.normal(0, 0.02, (3 * n, 3))


def test_a_sliding_registration_is_refused_by_its_hessian(rng: np.random.Generator) -> None:
    match = _corridor(rng)
    query = _corridor(rng) - [7.0, 0.0, 0.0]  # another stretch of the same corridor: fits anywhere along x
    open_verifier = Verifier(min_range=0.0, min_constraint=0.0)
    open_verifier.add_cloud(0, match)
    slid = verify(open_verifier, query, 0, 0.0)
    assert slid.accepted and slid.fitness > 0.8  # fitness alone accepts it
    guarded = Verifier(min_range=0.0)
    guarded.add_cloud(0, match)
    result = verify(guarded, query, 0, 0.0)
    assert not result.accepted and result.reason == "degenerate" and result.fitness > 0.8
    assert result.constraint < guarded.min_constraint
    # a box-shaped room pins every direction: accepted, with a large constraint
    end_wall = np.column_stack([np.full(3000, 12.0), rng.uniform(-4, 4, 3000), rng.uniform(0, 4, 3000)])
    room = np.vstack([match[match[:, 0] < 12.0], end_wall])
    guarded.add_cloud(1, room)
    boxed = verify(guarded, room[rng.random(len(room)) < 0.8] + [0.3, 0.0, 0.0], 1, 0.0)
    assert boxed.accepted and boxed.constraint >= guarded.min_constraint, boxed


def test_prepared_clouds_are_cached_by_size_and_prepared_again_when_evicted(rng: np.random.Generator) -> None:
    clouds = [rng.uniform(-20, 20, (3000, 3)).astype(np.float32) for _ in range(4)]
    probe = Verifier()
    one = probe.prepare(probe.downsample(clouds[0])).nbytes
    verifier = Verifier(prepared_cache_mb=2.5 * one / 1e6)  # room for two
    for k, xyz in enumerate(clouds):
        verifier.add_cloud(k, xyz)
    assert verifier.prepared_misses == 0
    query = verifier.prepared(3)
    assert verifier.check(query, 2, 0.0).fitness >= 0.0 and verifier.prepared_misses == 0  # 2 and 3 still prepared
    first = verifier.check(query, 0, 0.0)
    assert verifier.prepared_misses == 1  # 0 had left the cache: prepared again, same answer
    again = verifier.check(query, 0, 0.0)
    assert verifier.prepared_misses == 1 and again.fitness == first.fitness and np.array_equal(again.T, first.T)


def test_a_wrong_candidate_is_rejected_early_and_cheaply() -> None:
    query = _kitti_frame(0)
    wrong = load_scan(real_scan_path("nuscenes"), "nuscenes").xyz
    verifier = Verifier()
    verifier.add_cloud(0, wrong)
    result = verify(verifier, query, 0, 0.0)
    assert result.reason == "early_reject" and result.iterations <= verifier.coarse_iterations


# --------------------------------------------------------------------------- bird's-eye starts


def test_bev_shift_is_the_brute_force_best_overlay(rng: np.random.Generator) -> None:
    from mptf_ros.verification.registration import BEV_SHIFT_MAX, _occupancy, bev_shift

    world = rng.uniform(-40, 40, (4000, 3))
    for true_shift in ([5.0, -3.0], [-11.0, 7.0], [0.0, 0.0]):
        target = world + [*true_shift, 0.0]
        source = world[rng.random(len(world)) < 0.7]
        found = bev_shift(source, target)
        # Oracle: the overlap of the two grids for every shift in the window, with loops.
        n = int(round(2 * 48.0))
        a, b = _occupancy(source[:, :2], n), _occupancy(target[:, :2], n)
        k = int(BEV_SHIFT_MAX)
        best, best_score = None, -np.inf
        for di in range(-k, k + 1):
            for dj in range(-k, k + 1):
                shifted = np.zeros_like(a)
                src = a[max(0, -di): n - max(0, di), max(0, -dj): n - max(0, dj)]
                shifted[max(0, di): max(0, di) + src.shape[0], max(0, dj): max(0, dj) + src.shape[1]] = src
                score = float((shifted * b).sum())
                if score > best_score:
                    best, best_score = (di, dj), score
        assert tuple(found) == best
        assert np.allclose(found, true_shift)
    assert bev_shift(world[:5], world) is None


def _box_world_pair(seed: int, xyz_b: list[float], half_turn: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query scanned at ``xyz_b``, match scanned at the origin, T_match_query) in the
    recognizer tests' box world, LiDARs 1.8 m up; ``half_turn``: the query faces the other way."""
    from test_recognizer import box_world, scan_at

    world, rng = box_world(), np.random.default_rng(seed)
    pose_a = np.eye(4)
    pose_a[:3, 3] = [0.0, 0.0, 1.8]
    pose_b = np.eye(4)
    if half_turn:
        pose_b[:2, :2] = [[-1.0, 0.0], [0.0, -1.0]]
    pose_b[:3, 3] = [*xyz_b, 1.8]
    query, match = scan_at(world, pose_b, rng), scan_at(world, pose_a, rng)
    return query, match, np.linalg.inv(pose_a) @ pose_b


def test_yaw_search_steps_are_fine_enough_for_a_scan_8_m_away_driven_the_other_way() -> None:
    """The other lane, the other way, 8.5 m off, a signature yaw 75 degrees wrong: the yaw grid's
    nearest step must be within the coarse GICP's reach (30-degree steps left it 15 degrees
    off and the candidate was rejected early; 10-degree steps register it)."""
    query, match, T_gt = _box_world_pair(5, [3.0, 8.0], half_turn=True)
    verifier = Verifier(yaw_search=True)
    verifier.add_cloud(0, match)
    result = verify(verifier, query, 0, math.atan2(T_gt[1, 0], T_gt[0, 0]) + math.radians(75.0))
    assert result.accepted, result
    assert np.linalg.norm(result.T[:3, 3] - T_gt[:3, 3]) < 0.3 and _rotation_error_deg(result.T, T_gt) < 1.0


def test_start_hypotheses_register_the_other_lane_driving_the_other_way() -> None:
    query, match, T_gt = _box_world_pair(5, [3.0, 6.5], half_turn=True)  # 7 m off, the other way
    yaw_off = math.atan2(T_gt[1, 0], T_gt[0, 0]) + math.pi  # a signature yaw off by half a turn
    for hypotheses in (False, True):
        verifier = Verifier(start_hypotheses=hypotheses)
        verifier.add_cloud(0, match)
        result = verify(verifier, query, 0, yaw_off)
        if hypotheses:
            assert result.accepted, result
            assert np.linalg.norm(result.T[:3, 3] - T_gt[:3, 3]) < 0.3
            assert _rotation_error_deg(result.T, T_gt) < 1.0
        else:
            assert not result.accepted  # out of reach from zero translation and the wrong yaw


def test_a_prior_registers_what_the_signature_yaw_cannot_and_a_wrong_one_changes_nothing() -> None:
    """A localised robot's predicted pose, 0.8 m and 4 degrees off, registers the other lane
    driven the other way with no start search; a prediction 40 m off leaves the check as it
    is without one."""
    query, match, T_gt = _box_world_pair(5, [3.0, 6.5], half_turn=True)
    yaw_off = math.atan2(T_gt[1, 0], T_gt[0, 0]) + math.pi  # a signature yaw off by half a turn
    near = T_gt @ yaw_matrix(math.radians(4.0))
    near[:2, 3] += [0.8, -0.3]
    wrong = T_gt.copy()
    wrong[0, 3] += 40.0
    for hypotheses in (False, True):
        verifier = Verifier(start_hypotheses=hypotheses)
        verifier.add_cloud(0, match)
        prepared = verifier.prepare(verifier.downsample(query))
        plain = verifier.check(prepared, 0, yaw_off)
        assert plain.accepted == hypotheses, plain  # out of reach without a start search
        guided = verifier.check(prepared, 0, yaw_off, prior=near)
        assert guided.accepted, guided
        assert np.linalg.norm(guided.T[:3, 3] - T_gt[:3, 3]) < 0.3 and _rotation_error_deg(guided.T, T_gt) < 1.0
        astray = verifier.check(prepared, 0, yaw_off, prior=wrong)
        assert (astray.accepted, astray.reason) == (plain.accepted, plain.reason)
        np.testing.assert_allclose(astray.T, plain.T, atol=1e-9)
        via_keyframe = verifier.check_keyframe(None, query, [(0, yaw_off)], priors={0: near})
        assert via_keyframe[0].accepted
    with pytest.raises(ValueError, match="prior"):
        verifier.check(prepared, 0, yaw_off, prior=np.full((4, 4), np.nan))


def _thin_rings(xyz: np.ndarray, every_deg: float = 3.0, keep_deg: float = 1.0) -> np.ndarray:
    """The points of a scan (sensor at the origin) within ``keep_deg`` of every ``every_deg``
    of elevation: the same place as a sensor with fewer, wider-spaced beams sees it."""
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    return xyz[np.mod(elevation, every_deg) < keep_deg]


def test_a_scan_onto_a_sparser_sensors_scan_is_accepted_with_the_fitness_both_ways() -> None:
    """The right registration of a dense scan onto a sparse sensor's scan of the same place
    has a low fitness one way (the dense points between the sparse rings) and a high one the
    other; a wrong one overlaps neither way. The worker measures the same once told."""
    query, match, T_gt = _box_world_pair(6, [2.0, 1.0])
    sparse = _thin_rings(match)
    results = {}
    for both in (False, True):
        verifier = Verifier(fitness_both_ways=both, min_fitness=0.5)
        verifier.add_cloud(0, sparse)
        verifier.add_cloud(1, sparse + np.array([45.0, 0.0, 0.0], np.float32))  # nowhere near
        results[both] = verify(verifier, query, 0, 0.0)
        assert np.linalg.norm(results[both].T[:3, 3] - T_gt[:3, 3]) < 0.1  # registered right either way
        assert not verify(verifier, query, 1, 0.0).accepted
    assert (results[False].accepted, results[False].reason) == (False, "low_fitness")
    assert results[True].accepted and results[True].fitness > results[False].fitness + 0.3
    told = Verifier(min_fitness=0.5)
    told.set_fitness_both_ways(True)
    told.add_cloud(0, sparse)
    assert verify(told, query, 0, 0.0).fitness == pytest.approx(results[True].fitness)


def test_the_map_is_prepared_ahead_until_the_cache_is_full(tmp_path: Path, rng: np.random.Generator) -> None:
    """prepare_ahead prepares the loaded map's keyframes one a call, never evicting one."""
    clouds = {k: rng.uniform(-30, 30, (3000, 3)).astype(np.float32) for k in range(4)}
    saver = Verifier(cache_root=tmp_path / "a")
    for k, xyz in clouds.items():
        saver.store_cloud(k, xyz)
    binding = saver.save_map(tmp_path / "map.mptfdb", "m1", list(clouds))
    one = saver.prepare(saver.cloud(0)).nbytes
    saver.close()
    for room, expect in ((10.0, 4), (2.5, 2)):
        v = Verifier(cache_root=tmp_path / f"b{room}", prepared_cache_mb=room * one / 1e6)
        assert not v.prepare_ahead()  # no map loaded: nothing to do
        v.open_archive(tmp_path / "map.mptfdb", "m1", binding)
        done = 0
        while v.prepare_ahead():
            done += 1
        assert done == expect and len(v._prepared) == expect and not v.prepare_ahead()
        misses = v.prepared_misses
        v.prepared(0)
        assert v.prepared_misses == misses  # already prepared
        v.close()


def test_a_registration_beyond_max_translation_is_not_the_same_place() -> None:
    query, match, _ = _box_world_pair(6, [6.0, 0.0])
    for limit, accepted in ((0.0, True), (9.0, True), (4.0, False)):
        verifier = Verifier(max_translation=limit)
        verifier.add_cloud(0, match)
        result = verify(verifier, query, 0, 0.0)
        assert result.accepted == accepted, (limit, result)
        assert abs(np.linalg.norm(result.T[:3, 3]) - 6.0) < 0.3  # registered right either way
        if not accepted:
            assert result.reason == "too_far"
    with pytest.raises(ValueError, match="max_translation"):
        Verifier(max_translation=float("nan"))


def test_a_keyframe_searches_the_yaw_of_its_best_candidates_only() -> None:
    """The quarter-turn pair passes as a keyframe's first candidate and fails as its fourth:
    the yaw search runs for the best YAW_SEARCH_CANDIDATES matches only."""
    from mptf_ros.verification.verifier import YAW_SEARCH_CANDIDATES

    query, match, _ = _box_world_pair(8, [2.0, 5.0])
    far = query + np.array([40.0, 0.0, 0.0])  # nothing alike within reach: rejected
    verifier = Verifier(yaw_search=True)
    verifier.add_cloud(0, match)
    for k in range(1, YAW_SEARCH_CANDIDATES + 1):
        verifier.add_cloud(k, far)
    first = verifier.check_keyframe(None, query, [(0, math.pi / 2)])
    assert first[0].accepted, first
    late = verifier.check_keyframe(None, query, [(k, 0.0) for k in range(1, YAW_SEARCH_CANDIDATES + 1)]
                                   + [(0, math.pi / 2)])
    assert len(late) == YAW_SEARCH_CANDIDATES + 1 and not any(r.accepted for r in late), late


def test_yaw_search_registers_a_signature_yaw_a_quarter_turn_off() -> None:
    query, match, T_gt = _box_world_pair(8, [2.0, 5.0])
    yaw_off = math.pi / 2  # neither the yaw nor its opposite
    for search in (False, True):
        verifier = Verifier(yaw_search=search)
        verifier.add_cloud(0, match)
        result = verify(verifier, query, 0, yaw_off)
        assert result.accepted == search, result
        if search:
            assert np.linalg.norm(result.T[:3, 3] - T_gt[:3, 3]) < 0.3
            assert _rotation_error_deg(result.T, T_gt) < 1.0
