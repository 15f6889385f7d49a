"""Pose graph: a synthetic drive around one block, three laps, yaw-biased odometry, loop closures.

ATE here is the RMSE of the keyframe translations against the ground truth *without*
alignment: the graph fixes the first keyframe at its (true) pose, so both share one frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mptf_ros.loop_candidates import LoopCandidate
from mptf_ros.mapping.loop_closure_graph import LoopClosureGraph, optimise_trajectory
from conftest import ate_rmse

from mptf_ros.mapping.pose_graph import PoseGraph
from mptf_ros.poses import interpolate_pose, yaw_matrix

# ---------------------------------------------------------------- the synthetic drive


def _block_centreline(s: float, length: float = 120.0, width: float = 80.0, radius: float = 15.0) -> tuple[float, float, float]:
    """(x, y, heading) at arclength ``s`` on a rounded rectangle driven counter-clockwise."""
    a, b, q = length - 2 * radius, width - 2 * radius, math.pi * radius / 2
    parts = [
        ("s", a, (-length / 2 + radius, -width / 2), 0.0),
        ("a", q, (length / 2 - radius, -width / 2 + radius), -math.pi / 2),
        ("s", b, (length / 2, -width / 2 + radius), math.pi / 2),
        ("a", q, (length / 2 - radius, width / 2 - radius), 0.0),
        ("s", a, (length / 2 - radius, width / 2), math.pi),
        ("a", q, (-length / 2 + radius, width / 2 - radius), math.pi / 2),
        ("s", b, (-length / 2, width / 2 - radius), -math.pi / 2),
        ("a", q, (-length / 2 + radius, -width / 2 + radius), math.pi),
    ]
    s %= sum(p[1] for p in parts)
    for kind, ln, (ox, oy), h in parts:
        if s <= ln:
            if kind == "s":
                return ox + s * math.cos(h), oy + s * math.sin(h), h
            ang = h + s / radius
            return ox + radius * math.cos(ang), oy + radius * math.sin(ang), ang + math.pi / 2
        s -= ln
    raise AssertionError("unreachable")


@dataclass
class Drive:
    truth: list[np.ndarray]
    odometry: list[np.ndarray]
    loops: list[tuple[int, int, np.ndarray]]  # (query, match, T_match_query)
    wrong: int
    per_lap: int


def _drive(laps: int = 3, step: float = 2.0, yaw_bias_per_m: float = 0.001, outlier_rate: float = 0.0, every: int = 5) -> Drive:
    rng = np.random.default_rng(11)
    perimeter = 2 * (120 - 30) + 2 * (80 - 30) + 2 * math.pi * 15
    per_lap = int(perimeter / step)
    truth = []
    for lap in range(laps):
        lateral = rng.uniform(-1.0, 1.0)  # each lap in a slightly different lane position
        for i in range(per_lap):
            x, y, h = _block_centreline(i * step + lap * 0.7)
            T = yaw_matrix(h + rng.normal(0, 0.02))
            T[:2, 3] = [x - lateral * math.sin(h), y + lateral * math.cos(h)]
            truth.append(T)
    # Odometry: the true relative motion, a yaw-rate bias and small noise, chained from the truth's start.
    odometry = [truth[0].copy()]
    for a, b in zip(truth[:-1], truth[1:]):
        noise = yaw_matrix(yaw_bias_per_m * step + rng.normal(0, 0.001))
        noise[:3, 3] = rng.normal(0, 0.02, 3) * [1, 1, 0.2]
        odometry.append(odometry[-1] @ np.linalg.inv(a) @ b @ noise)
    # True loops from ground-truth proximity (every 5th keyframe of a later lap), a few cm of noise.
    xyz = np.array([T[:3, 3] for T in truth])
    loops, wrong = [], 0
    rng_wrong = np.random.default_rng(12)  # own stream: the true loops are the same with or without
    for q in range(per_lap, len(truth), every):
        dist = np.linalg.norm(xyz[: q - per_lap // 2] - xyz[q], axis=1)
        m = int(np.argmin(dist))
        if dist[m] > 3.0:
            continue
        noise = yaw_matrix(rng.normal(0, 0.005))
        noise[:3, 3] = rng.normal(0, 0.05, 3)
        loops.append((q, m, np.linalg.inv(truth[m]) @ truth[q] @ noise))
        if rng_wrong.random() < outlier_rate:
            # A wrong candidate: a place 30 m or more away, claimed to be the same place.
            far = np.flatnonzero(np.linalg.norm(xyz[:q] - xyz[q], axis=1) >= 30.0)
            claimed = yaw_matrix(rng_wrong.normal(0, 0.1))
            claimed[:2, 3] = rng_wrong.normal(0, 1.0, 2)
            loops.append((q, int(rng_wrong.choice(far)), claimed))
            wrong += 1
    return Drive(truth, odometry, loops, wrong, per_lap)


def _solve(drive: Drive, robust: str, incremental: bool) -> dict[int, np.ndarray]:
    graph = PoseGraph(robust=robust, incremental=incremental)
    by_query: dict[int, list[tuple[int, np.ndarray]]] = {}
    for q, m, T in drive.loops:
        by_query.setdefault(q, []).append((m, T))
    for key, pose in enumerate(drive.odometry):
        graph.add_odometry(key, pose)
        for m, T in by_query.get(key, []):  # loops arrive as the query keyframe is driven
            graph.add_loop(key, m, T)
        if incremental and key in by_query:
            graph.optimize()
    graph.optimize()
    poses = graph.poses()
    np.testing.assert_allclose(poses[0], drive.truth[0], atol=1e-6)  # the first key stays fixed
    return poses


@pytest.fixture(scope="module")
def clean() -> Drive:
    return _drive()


@pytest.fixture(scope="module")
def with_outliers() -> Drive:
    return _drive(outlier_rate=0.2)


def _ate(poses: dict[int, np.ndarray], drive: Drive) -> float:
    return ate_rmse(poses, dict(enumerate(drive.truth)))


def test_the_scenario_is_what_it_claims(clean: Drive, with_outliers: Drive) -> None:
    assert len(clean.truth) == 3 * clean.per_lap
    assert len(clean.loops) > 50
    queries = {q for q, _, _ in with_outliers.loops}
    assert 0.1 < with_outliers.wrong / len(queries) < 0.3
    xyz = np.array([T[:3, 3] for T in with_outliers.truth])
    wrong = [(q, m) for q, m, _ in with_outliers.loops if np.linalg.norm(xyz[q] - xyz[m]) > 3.0]
    assert len(wrong) == with_outliers.wrong
    assert all(np.linalg.norm(xyz[q] - xyz[m]) >= 30.0 for q, m in wrong)
    assert _ate(dict(enumerate(clean.odometry)), clean) > 10.0  # the drift is real


@pytest.mark.parametrize(("robust", "incremental"), [("cauchy", False), ("gnc", False), ("cauchy", True)])
def test_loops_cut_the_drift_and_survive_wrong_candidates(
    clean: Drive, with_outliers: Drive, robust: str, incremental: bool
) -> None:
    ate_odometry = _ate(dict(enumerate(clean.odometry)), clean)
    ate_clean = _ate(_solve(clean, robust, incremental), clean)
    assert ate_clean * 5.0 <= ate_odometry, (ate_clean, ate_odometry)
    ate_dirty = _ate(_solve(with_outliers, robust, incremental), with_outliers)
    assert ate_dirty <= 1.5 * ate_clean, (ate_dirty, ate_clean)


def test_a_gaussian_loop_factor_is_ruined_by_wrong_candidates(clean: Drive, with_outliers: Drive) -> None:
    ate_clean = _ate(_solve(clean, "none", False), clean)
    ate_dirty = _ate(_solve(with_outliers, "none", False), with_outliers)
    assert ate_clean * 5.0 <= _ate(dict(enumerate(clean.odometry)), clean)
    assert ate_dirty > 10.0 * ate_clean, (ate_dirty, ate_clean)


def test_residuals_single_out_the_wrong_loops(with_outliers: Drive) -> None:
    graph = PoseGraph(robust="cauchy")
    for key, pose in enumerate(with_outliers.odometry):
        graph.add_odometry(key, pose)
    for q, m, T in with_outliers.loops:
        graph.add_loop(q, m, T)
    graph.optimize()
    xyz = np.array([T[:3, 3] for T in with_outliers.truth])
    for loop, metres, _radians in graph.loop_errors():
        is_wrong = np.linalg.norm(xyz[loop.key_query] - xyz[loop.key_match]) > 3.0
        assert (metres > 5.0) == is_wrong, (loop.key_query, loop.key_match, metres)


def test_exports_read_back_with_evo(tmp_path: Path, clean: Drive) -> None:
    file_interface = pytest.importorskip("evo.tools.file_interface")
    graph = PoseGraph()
    for key, pose in enumerate(clean.odometry[:50]):
        graph.add_odometry(10 + key, pose)
    graph.add_loop(59, 10, np.linalg.inv(clean.truth[0]) @ clean.truth[49])
    graph.optimize()
    poses = graph.poses()
    stamps = {k: 100.0 + 0.1 * i for i, k in enumerate(poses)}
    tum = file_interface.read_tum_trajectory_file(str(graph.write_tum(tmp_path / "traj.tum", stamps)))
    np.testing.assert_allclose(tum.timestamps, list(stamps.values()))
    np.testing.assert_allclose(np.array(tum.poses_se3), np.array(list(poses.values())), atol=1e-5)
    kitti = file_interface.read_kitti_poses_file(str(graph.write_kitti(tmp_path / "traj.kitti")))
    np.testing.assert_allclose(np.array(kitti.poses_se3), np.array(list(poses.values())), atol=1e-6)
    with pytest.raises(ValueError, match="stamps"):
        graph.write_tum(tmp_path / "short.tum", [0.0, 1.0])


def test_bad_input_is_refused() -> None:
    graph = PoseGraph()
    graph.add_odometry(0, np.eye(4))
    with pytest.raises(ValueError, match="already added"):
        graph.add_odometry(0, np.eye(4))
    with pytest.raises(ValueError, match="4x4"):
        graph.add_odometry(1, np.eye(3))
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    with pytest.raises(ValueError, match="rigid"):
        graph.add_odometry(1, sheared)
    with pytest.raises(ValueError, match="keyframe 7"):
        graph.add_loop(7, 0, np.eye(4))
    with pytest.raises(ValueError, match="unknown robust kernel"):
        PoseGraph(robust="l1")
    with pytest.raises(ValueError, match="GNC is a batch method"):
        PoseGraph(robust="gnc", incremental=True)
    # Settings come through the one schema (the node's parameters, config/pose_graph.yaml).
    from mptf_ros.config import PoseGraphConfig, config_from_dict

    with pytest.raises(ValueError, match="unknown settings"):
        config_from_dict({"kernel": "cauchy"}, PoseGraphConfig)
    cfg = config_from_dict({"robust_kernel": "huber", "loop_sigmas": [0.3, 0.03]}, PoseGraphConfig)
    assert PoseGraph(robust=cfg.robust_kernel, loop_sigmas=tuple(cfg.loop_sigmas)).robust == "huber"


# ---------------------------------------------------------------- the stream driver (node, replay)


def _candidate(drive: Drive, q: int, m: int, T: np.ndarray, stamps: np.ndarray, fitness: float = 0.8) -> LoopCandidate:
    c = LoopCandidate(query_stamp=stamps[q], match_stamp=stamps[m], query_id=q, match_id=m, distance=0.1, yaw=0.0, fitness=fitness)
    return c.with_transform(T)


def test_aligned_ate_removes_a_rigid_offset(rng: np.random.Generator) -> None:
    truth = {k: yaw_matrix(0.0) for k in range(50)}
    for T in truth.values():
        T[:3, 3] = rng.uniform(-20, 20, 3)
    offset = yaw_matrix(0.3)
    offset[:3, 3] = [5.0, -2.0, 1.0]
    moved = {k: offset @ T for k, T in truth.items()}
    assert ate_rmse(moved, truth) > 1.0
    assert ate_rmse(moved, truth, align=True) == pytest.approx(0.0, abs=1e-9)


def test_interpolate_pose_halfway() -> None:
    a, b = yaw_matrix(0.0), yaw_matrix(0.4)
    b[:3, 3] = [2.0, 0.0, 1.0]
    mid = interpolate_pose(1.5, 1.0, a, 2.0, b)
    assert math.atan2(mid[1, 0], mid[0, 0]) == pytest.approx(0.2)
    np.testing.assert_allclose(mid[:3, 3], [1.0, 0.0, 0.5])


def test_stream_driver_carries_loops_from_cloud_stamps_to_keyframes() -> None:
    # Exact odometry: the loop factor between keyframes must equal their odometry difference.
    drive = _drive(laps=2, step=0.5, yaw_bias_per_m=0.0, every=7)
    stamps = 0.1 * np.arange(len(drive.truth))
    driver = LoopClosureGraph(graph=PoseGraph(incremental=False), keyframe_distance=2.0, keyframe_angle=1.0)
    for t, T in zip(stamps, drive.truth):
        driver.add_odometry(t, T)
    assert len(driver.graph) < len(drive.truth) / 3  # keyframes are sparse
    q, m, _ = drive.loops[3]
    assert stamps[q] not in driver.keyframe_stamps  # the candidate sits between keyframes
    T_mq = np.linalg.inv(drive.truth[m]) @ drive.truth[q]
    assert driver.add_candidates([_candidate(drive, q, m, T_mq, stamps)]) == 1
    loop = driver.graph.loops[0]
    expected = np.linalg.inv(driver.graph.odometry(loop.key_match)) @ driver.graph.odometry(loop.key_query)
    np.testing.assert_allclose(loop.T_match_query, expected, atol=1e-3)
    assert loop.key_query == driver.nearest_keyframe(stamps[q]) and loop.key_match == driver.nearest_keyframe(stamps[m])


def test_stream_driver_filters_and_waits_for_odometry() -> None:
    drive = _drive(laps=2, step=0.5, yaw_bias_per_m=0.0, every=7)
    stamps = 0.1 * np.arange(len(drive.truth))
    driver = LoopClosureGraph(graph=PoseGraph(incremental=True), keyframe_distance=2.0, min_fitness=0.5)
    q, m, T = drive.loops[0]
    for t, pose in zip(stamps[: q - 10], drive.truth[: q - 10]):
        driver.add_odometry(t, pose)
    no_pose = LoopCandidate(query_stamp=stamps[q], match_stamp=stamps[m], fitness=0.9)
    weak = _candidate(drive, q, m, T, stamps, fitness=0.2)
    unverified = _candidate(drive, q, m, T, stamps, fitness=float("nan"))
    good = _candidate(drive, q, m, T, stamps)
    assert driver.add_candidates([no_pose, weak, unverified]) == 0
    assert driver.add_candidates([good]) == 0  # the query is newer than the odometry: it waits
    assert driver.counts["no_pose"] == 1 and driver.counts["low_fitness"] == 2 and not driver.graph.loops
    for t, pose in zip(stamps[q - 10 :], drive.truth[q - 10 :]):
        driver.add_odometry(t, pose)
    assert driver.counts["loops"] == 1 and len(driver.graph.loops) == 1
    driver.optimize()
    assert driver.current_pose() is not None


def test_offline_trajectory_from_odometry_and_candidates(tmp_path: Path) -> None:
    drive = _drive(step=0.5, every=20, outlier_rate=0.2)
    stamps = 0.1 * np.arange(len(drive.truth))
    odometry = list(zip(stamps, drive.odometry))
    candidates = [_candidate(drive, q, m, T, stamps) for q, m, T in drive.loops]
    driver = optimise_trajectory(odometry, candidates, keyframe_distance=2.0, max_loops_per_query=2)
    assert driver.counts["loops"] == len(candidates)
    truth_at_kf = {k: drive.truth[int(round(t / 0.1))] for k, (t, _) in enumerate(driver.trajectory())}
    odom_at_kf = {k: driver.graph.odometry(k) for k in truth_at_kf}
    ate_odometry = ate_rmse(odom_at_kf, truth_at_kf)
    ate = ate_rmse(dict(enumerate(p for _, p in driver.trajectory())), truth_at_kf)
    assert ate * 5.0 <= ate_odometry, (ate, ate_odometry)
    tum = np.loadtxt(driver.write_tum(tmp_path / "optimised.tum"))
    assert tum.shape == (len(driver.graph), 8)
    np.testing.assert_allclose(tum[:, 0], driver.keyframe_stamps)


# ---------------------------------------------------------------- what the stream driver refuses


def _lap_driver(now: list[float] | None = None, **settings: object) -> tuple[LoopClosureGraph, Drive, np.ndarray]:
    """Two laps of the block at 2 m steps, every step a keyframe, the true loops of the second
    lap added (so the graph is constrained), iSAM2 as in the node. ``now``: the time the
    driver's clock reads (a one-element list), ten seconds on with every odometry message."""
    drive = _drive(laps=2, step=2.0, every=10)
    stamps = 0.1 * np.arange(len(drive.truth))
    driver = LoopClosureGraph(graph=PoseGraph(incremental=True), keyframe_distance=1.0, **settings)
    by_query = {q: (m, T) for q, m, T in drive.loops[:-1]}  # the last one is left for the test
    for i, (t, T) in enumerate(zip(stamps, drive.odometry)):
        if now is not None:
            now[0] += 10.0
        driver.add_odometry(t, T)
        driver.update()
        if i in by_query:
            m, L = by_query[i]
            assert driver.add_candidates([_candidate(drive, i, m, L, stamps)]) == 1
            driver.optimize()
    return driver, drive, stamps


def test_stream_driver_skips_and_counts_every_candidate_it_cannot_use() -> None:
    now = [0.0]
    driver, drive, stamps = _lap_driver(now, max_loop_translation=30.0, loop_gate_chi2=40.0, max_loops_per_second=2.0,
                                        max_pending=1, clock=lambda: now[0])
    loops = driver.counts["loops"]
    q, m, T = drive.loops[-1]
    good = _candidate(drive, q, m, T, stamps)

    def changed(c: LoopCandidate) -> LoopCandidate:
        now[0] += 10.0  # the rate limit never bites here
        return c

    def with_(**values: float) -> LoopCandidate:
        c = _candidate(drive, q, m, T, stamps)
        for k, v in values.items():
            setattr(c, k, v)
        return c

    far = np.eye(4)
    far[0, 3] = 31.0
    skipped = {
        "no_pose": LoopCandidate(query_stamp=stamps[q], match_stamp=stamps[m], fitness=0.9),
        "non_finite": with_(x=math.inf),
        "bad_quaternion": with_(qx=0.0, qy=0.0, qz=0.0, qw=0.0),
        "bad_fitness": with_(fitness=1.5),
        "too_far": _candidate(drive, q, m, far, stamps),
        "low_fitness": with_(fitness=0.1),
        "no_odometry": with_(match_stamp=-50.0),
        "same_keyframe": with_(match_stamp=stamps[q]),
    }
    for reason, c in skipped.items():
        before = dict(driver.counts)
        assert driver.add_candidates([changed(c)]) == 0, reason
        grew = {k for k in driver.counts if driver.counts[k] != before[k]} - {"candidates"}
        assert grew == {reason}, (reason, grew)
        assert reason in driver.last_skip
    for c in (with_(query_stamp=math.nan), with_(y=math.nan), with_(qw=2.0), with_(x=1e308)):  # the same reasons again
        assert driver.add_candidates([changed(c)]) == 0
    assert (driver.counts["non_finite"], driver.counts["bad_quaternion"], driver.counts["too_far"]) == (3, 2, 2)
    # Consistency: a loop 5 m off the constrained graph is skipped; loose it would have passed.
    shifted = T.copy()
    shifted[0, 3] += 5.0
    assert driver.add_candidates([changed(_candidate(drive, q, m, shifted, stamps))]) == 0
    assert driver.counts["inconsistent"] == 1 and "Mahalanobis" in driver.last_skip
    # Rate: two a second (a burst of two), the third in the same second waits for a token.
    now[0] += 10.0
    assert [driver.add_candidates([with_(match_stamp=-50.0)]) for _ in range(3)] == [0, 0, 0]
    assert driver.counts["rate_limited"] == 1 and driver.counts["no_odometry"] == 3
    # Waiting: one candidate may wait for odometry; a second pushes it out.
    future = [with_(query_stamp=stamps[-1] + 5.0 + k) for k in range(2)]
    driver.add_candidates([changed(future[0])])
    driver.add_candidates([changed(future[1])])
    assert driver.waiting == 1 and driver.counts["expired"] == 1
    # And a good loop still gets in.
    assert driver.add_candidates([changed(good)]) == 1 and driver.counts["loops"] == loops + 1
    driver.optimize()
    assert driver.counts["optimisation_failures"] == 0


def test_stream_driver_refuses_odometry_it_cannot_use_and_goes_on() -> None:
    driver = LoopClosureGraph(graph=PoseGraph(incremental=True), keyframe_distance=1.0)
    assert driver.add_odometry_xyzquat(0.0, (0, 0, 0, 0, 0, 0, 1)) == 0
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    refused = [(1.0, (math.nan, 0, 0, 0, 0, 0, 1)), (1.0, (0, 0, 0, 0, 0, 0, 0)), (1.0, (0, 0, 0, 0, 0, 0, 3.0)),
               (1.0, (1e9, 0, 0, 0, 0, 0, 1)), (math.inf, (1, 0, 0, 0, 0, 0, 1))]
    for stamp, values in refused:
        assert driver.add_odometry_xyzquat(stamp, values) is None
    assert driver.add_odometry(1.0, sheared) is None and driver.add_odometry(1.0, np.full((4, 4), np.inf)) is None
    assert driver.counts["odometry_refused"] == 7 and driver.counts["odometry"] == 1
    assert driver.add_odometry_xyzquat(0.0, (2, 0, 0, 0, 0, 0, 1)) is None and driver.counts["out_of_order"] == 1
    assert driver.add_odometry_xyzquat(1.0, (2, 0, 0, 0, 0, 0, 1)) == 1
    driver.update()
    np.testing.assert_allclose(driver.trajectory()[-1][1][:3, 3], [2, 0, 0], atol=1e-6)


@pytest.mark.parametrize("incremental", [True, False])
def test_a_failed_optimisation_rolls_back_to_the_last_good_estimate(incremental: bool) -> None:
    """A loop 1e308 m long overflows GTSAM (iSAM2: an indeterminate system; batch LM: an infinite
    error it cannot lower, so it would stay at its start for good): the solve is rolled back
    without that loop, counted, and later loops go in as before."""
    drive = _drive(laps=2, step=2.0, every=10)
    graph = PoseGraph(incremental=incremental)
    for key, pose in enumerate(drive.odometry):
        graph.add_odometry(key, pose)
    for q, m, T in drive.loops[:5]:
        graph.add_loop(q, m, T)
    graph.optimize()
    good = graph.poses()
    q, m, T = drive.loops[5]
    absurd = T.copy()
    absurd[0, 3] = 1e308
    graph.add_loop(q, m, absurd)
    graph.optimize()
    assert graph.failures == 1 and len(graph.rolled_back) == 1 and graph.rolled_back[0].T_match_query[0, 3] == 1e308
    assert len(graph.loops) == 5 and graph.last_failure
    for key, pose in graph.poses().items():
        np.testing.assert_allclose(pose, good[key], atol=0.05)  # iSAM2 starts again from the last good estimate
    # Of several loops on trial only the one that fails stays out.
    for q, m, T in drive.loops[5:8]:
        graph.add_loop(q, m, T)
    graph.add_loop(q, m, absurd)
    for q, m, T in drive.loops[8:10]:
        graph.add_loop(q, m, T)
    graph.optimize()
    assert graph.failures == 3 and len(graph.rolled_back) == 2 and len(graph.loops) == 10
    assert all(np.isfinite(p).all() for p in graph.poses().values())
    assert max(metres for _, metres, _ in graph.loop_errors()) < 1.0


def test_loop_mahalanobis_is_wide_where_the_graph_is_loose_and_tight_where_loops_tie_it() -> None:
    drive = _drive(laps=2, step=2.0, every=10)
    graph = PoseGraph(incremental=True)
    loops = {q: (m, T) for q, m, T in drive.loops}
    first = min(loops)
    distances = []
    for key, pose in enumerate(drive.odometry):
        graph.add_odometry(key, pose)
        if key in loops:
            m, T = loops[key]
            shifted = T.copy()
            shifted[0, 3] += 5.0  # the same pair, claimed 5 m off
            distances.append((key, graph.loop_mahalanobis(key, m, T), graph.loop_mahalanobis(key, m, shifted)))
            graph.add_loop(key, m, T)
            graph.optimize()
    key, true_first, shifted_first = distances[0]
    assert key == first and true_first < 40.0 and shifted_first < 40.0  # after a lap of odometry alone: both fit
    assert all(d_true < 10.0 and d_shifted > 40.0 for _, d_true, d_shifted in distances[2:]), distances
