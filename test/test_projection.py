"""Projections against a plain loop reference, on random clouds and the real scans."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest
from conftest import real_scan_path

from mptf_ros.descriptors.projection import (
    EPS_IT,
    EPS_P,
    azimuth_columns,
    input_views,
    ndt_bev,
    range_image,
    rotate_z,
    standard_bev,
)
from mptf_ros.sensors.pointcloud import load_scan
from mptf_ros.sensors.sensor_config import SensorConfig

EDGE = 1e-4  # points this close (in bin units) to a bin edge may fall either side


def _near_edge(value: float) -> bool:
    return abs(value - round(value)) < EDGE


def reference_views(xyz: np.ndarray, intensity: np.ndarray, cfg: SensorConfig):
    """The projection formulas written plainly, one point and one cell at a time, in float64.

    Returns (riv, bev_raw, ambiguous_pixels, ambiguous_cells): the sets hold the pixels and
    cells that a point within float rounding of a bin edge could have fallen into.
    """
    h, w = cfg.height, cfg.width
    riv = np.zeros((2, h, w))
    best = {}
    amb_pix: set[tuple[int, int]] = set()
    cells: dict[tuple[int, int], list[int]] = defaultdict(list)
    amb_cells: set[tuple[int, int]] = set()
    for i in range(xyz.shape[0]):
        x, y, z = (float(c) for c in xyz[i])
        u_cont = (math.pi - math.atan2(y, x)) / (2 * math.pi) * w
        u = int(math.floor(u_cont)) % w
        u_edge = _near_edge(u_cont)
        r = math.sqrt(x * x + y * y + z * z)
        if r >= cfg.min_range:
            pitch = math.degrees(math.asin(max(-1.0, min(1.0, z / r))))
            v_cont = (cfg.fov_up - pitch) / (cfg.fov_up - cfg.fov_down) * h
            v = min(max(int(math.floor(v_cont)), 0), h - 1)
            if (v, u) in best and abs(r - best[(v, u)][0]) < 1e-6 * r:
                amb_pix.add((v, u))  # a depth tie within float32 rounding: either may win
            if (v, u) not in best or r < best[(v, u)][0]:
                best[(v, u)] = (r, float(intensity[i]))
            if u_edge or (0 < v_cont < h and _near_edge(v_cont)) or abs(r - cfg.min_range) < 1e-4:
                for dv in (-1, 0, 1):
                    for du in (-1, 0, 1):
                        amb_pix.add((min(max(v + dv, 0), h - 1), (u + du) % w))
        rho = math.hypot(x, y)
        if cfg.min_range <= rho < cfg.max_range:
            row_cont = rho / cfg.max_range * h
            row = int(math.floor(row_cont))
            cells[(row, u)].append(i)
            if u_edge or _near_edge(row_cont) or abs(rho - cfg.min_range) < 1e-4 or abs(rho - cfg.max_range) < 1e-4:
                for dr in (-1, 0, 1):
                    for du in (-1, 0, 1):
                        amb_cells.add((row + dr, (u + du) % w))
    for (v, u), (r, it) in best.items():
        riv[0, v, u] = min(r / cfg.max_range, 1.0)
        riv[1, v, u] = min(max(it / cfg.intensity_max, 0.0), 1.0)

    bev = np.zeros((4, h, w))
    two_pi_e = 2 * math.pi * math.e
    for (row, u), idx in cells.items():
        p = xyz[idx].astype(np.float64)
        n = len(idx)
        mu = p.mean(axis=0)
        s = np.zeros((3, 3))
        for j in range(n):
            d = p[j] - mu
            s += np.outer(d, d)
        s = s / (n - 1) if n > 1 else s
        s_reg = s + EPS_P * np.eye(3)
        s_inv = np.linalg.inv(s_reg)
        pds = sum(math.exp(-0.5 * float((p[j] - mu) @ s_inv @ (p[j] - mu))) for j in range(n))
        en = 0.5 * math.log(two_pi_e**3 * np.linalg.det(s_reg))
        it = np.clip(intensity[idx].astype(np.float64) / cfg.intensity_max, 0.0, 1.0)
        it_mu = it.mean()
        var = sum((v - it_mu) ** 2 for v in it) / (n - 1) if n > 1 else 0.0
        var += EPS_IT
        pds_it = sum(math.exp(-0.5 * (v - it_mu) ** 2 / var) for v in it)
        en_it = 0.5 * math.log(two_pi_e * var)
        bev[:, row, u] = (pds, en, pds_it, en_it)
    return riv, bev, amb_pix, amb_cells


def _mask(shape_hw, ambiguous) -> np.ndarray:
    mask = np.ones(shape_hw, dtype=bool)
    for v, u in ambiguous:
        if 0 <= v < shape_hw[0]:
            mask[v, u] = False
    return mask


def _compare(xyz, intensity, cfg):
    riv_ref, bev_ref, amb_pix, amb_cells = reference_views(xyz, intensity, cfg)
    riv = range_image(xyz, intensity, cfg)
    bev = ndt_bev(xyz, intensity, cfg, raw=True)
    pix_ok = _mask(riv.shape[1:], amb_pix)
    cell_ok = _mask(bev.shape[1:], amb_cells)
    assert pix_ok.mean() > 0.95 and cell_ok.mean() > 0.95  # the edge allowance stays small
    # Same pixels and cells occupied.
    np.testing.assert_array_equal(riv[0][pix_ok] > 0, riv_ref[0][pix_ok] > 0)
    np.testing.assert_array_equal(bev[0][cell_ok] > 0, bev_ref[0][cell_ok] > 0)
    np.testing.assert_allclose(riv[:, pix_ok], riv_ref[:, pix_ok], rtol=1e-4, atol=1e-6)
    # Entropies cross zero, so compare them with an absolute floor of 1e-4 of their scale.
    np.testing.assert_allclose(bev[:, cell_ok], bev_ref[:, cell_ok], rtol=1e-4, atol=1e-5)
    return int((bev_ref[0] > 0).sum())


def test_views_match_loop_reference_on_random_clouds(rng):
    cfg = SensorConfig(height=16, width=96, fov_up=10.0, fov_down=-20.0, max_range=40.0, min_range=1.0)
    for _ in range(3):
        n = 3000
        # Clustered points so that cells hold many points (real covariances), plus a spread.
        centres = rng.uniform(-30, 30, size=(40, 3)) * np.array([1, 1, 0.1])
        xyz = centres[rng.integers(0, 40, n)] + rng.normal(scale=0.4, size=(n, 3))
        xyz = np.vstack([xyz, rng.uniform(-45, 45, size=(500, 3))]).astype(np.float32)
        intensity = rng.uniform(0, 300, size=xyz.shape[0]).astype(np.float32)  # some above max: clipped
        occupied = _compare(xyz, intensity, cfg)
        assert occupied > 100


@pytest.mark.parametrize("fmt", ["kitti", "nuscenes", "nclt"])
def test_views_match_loop_reference_on_real_scans(fmt):
    cloud = load_scan(real_scan_path(fmt), fmt)
    cfg = SensorConfig.preset(fmt)
    occupied = _compare(cloud.xyz, cloud.intensity, cfg)
    assert occupied > 2000


@pytest.mark.parametrize("fmt", ["kitti", "nuscenes"])
def test_rotation_shifts_columns(fmt):
    cloud = load_scan(real_scan_path(fmt), fmt)
    cfg = SensorConfig.preset(fmt)
    riv0, bev0 = input_views(cloud.xyz, cloud.intensity, cfg)
    for k in (1, 37, 500):
        rotated = rotate_z(cloud.xyz, k * 2 * math.pi / cfg.width)
        riv1, bev1 = input_views(rotated, cloud.intensity, cfg)
        # rotating by +theta moves columns by -theta W / 2pi.
        expected_riv = np.roll(riv0, -k, axis=2)
        expected_bev = np.roll(bev0, -k, axis=2)
        riv_same = np.isclose(riv1, expected_riv, rtol=1e-4, atol=1e-5).all(axis=0).mean()
        bev_same = np.isclose(bev1, expected_bev, rtol=1e-4, atol=1e-5).all(axis=0).mean()
        assert riv_same >= 0.999, (k, riv_same)
        assert bev_same >= 0.999, (k, bev_same)
        # And the opposite sign is clearly wrong: the test can fail.
        assert np.isclose(riv1, np.roll(riv0, k, axis=2), rtol=1e-4, atol=1e-5).all(axis=0).mean() < 0.9


def test_azimuth_convention():
    # Column 0 looks backwards (-x); +y (left, 90 deg) is a quarter turn before the middle.
    w = 1056
    pts = np.array([[-10, 0.001, 0], [10, 0, 0], [0, 10, 0], [0, -10, 0]], dtype=np.float32)
    np.testing.assert_array_equal(azimuth_columns(pts, w), [0, w // 2, w // 4, 3 * w // 4])


def test_azimuth_columns_equal_the_float64_formula_at_column_edges(rng):
    """The columns come from a float32 angle with a float64 redo near edges: they must equal
    The column formula in float64 everywhere, also for points placed on and around every edge
    and for quantised coordinates (NCLT stores 5 mm steps)."""
    w = 1056
    k = rng.integers(0, w, 200_000)
    theta = np.pi - 2 * np.pi * (k + rng.uniform(-1e-5, 1e-5, k.size)) / w
    r = rng.uniform(1, 80, k.size)
    on_edges = np.stack([r * np.cos(theta), r * np.sin(theta), np.zeros_like(r)], axis=1)
    quantised = np.round(rng.uniform(-80, 80, (200_000, 3)) / 0.005) * 0.005
    special = np.array([[-1, 0, 0], [-1, -0.0, 0], [1e-30, 0, 0], [-1e-30, 0, 0], [0, 1, 0], [0, -1, 0]])
    for xyz in (on_edges, quantised, special, rng.uniform(-80, 80, (200_000, 3))):
        xyz = xyz.astype(np.float32)
        x, y = xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64)
        want = np.floor((np.pi - np.arctan2(y, x)) / (2 * np.pi) * w).astype(np.int64) % w
        np.testing.assert_array_equal(azimuth_columns(xyz, w), want)


def test_range_image_depth_priority_and_fov_clipping():
    cfg = SensorConfig(height=8, width=64, fov_up=10.0, fov_down=-10.0, max_range=50.0, min_range=1.0, intensity_max=100.0)
    xyz = np.array(
        [[10, 0, 0], [20, 0, 0], [5, 0, -0.0001], [0.5, 0, 0], [10, 0, 30], [10, 0, -30], [100, 0.0, 0.0]],
        dtype=np.float32,
    )
    intensity = np.array([10, 20, 50, 90, 30, 40, 70], dtype=np.float32)
    riv = range_image(xyz, intensity, cfg)
    u = azimuth_columns(xyz[:1], cfg.width)[0]
    v_mid = int(math.floor((10 - 0.0) / 20 * 8))
    # Nearest of the three forward points wins (the one at 0.5 m is below min_range).
    assert riv[0, v_mid, u] == pytest.approx(5 / 50)
    assert riv[1, v_mid, u] == pytest.approx(0.5)
    # Points above/below the field of view land in the edge rows; ranges beyond max clip to 1.
    assert riv[0, 0, u] == pytest.approx(math.hypot(10, 30) / 50)
    assert riv[0, 7, u] == pytest.approx(math.hypot(10, 30) / 50)
    assert (riv[0] > 0).sum() == 3


def test_ndt_bev_normalised_in_unit_range_and_empty_cells_zero(rng):
    cloud_xyz = rng.normal(scale=15.0, size=(5000, 3)).astype(np.float32)
    intensity = rng.uniform(0, 255, size=5000).astype(np.float32)
    cfg = SensorConfig.nuscenes()
    bev = ndt_bev(cloud_xyz, intensity, cfg)
    raw = ndt_bev(cloud_xyz, intensity, cfg, raw=True)
    assert bev.dtype == np.float32 and bev.shape == (4, 32, 1056)
    assert bev.min() >= 0.0 and bev.max() <= 1.0
    empty = raw[0] == 0
    assert empty.any() and (~empty).any()
    assert (bev[:, empty] == 0).all()
    assert (bev[0, ~empty] > 0).all()
    # The transform is monotonic: ordering of PDS_p preserved among occupied cells.
    order = np.argsort(raw[0][~empty], kind="stable")
    assert np.all(np.diff(bev[0][~empty][order]) >= -1e-7)


def test_standard_bev(rng):
    cfg = SensorConfig(height=4, width=8, max_range=40.0, min_range=1.0, intensity_max=100.0)
    xyz = np.array([[5, 0.1, -1.0], [5, 0.2, 1.0], [5, 0.15, 3.0]], dtype=np.float32)
    bev = standard_bev(xyz, np.array([10, 20, 30], dtype=np.float32), cfg)
    cell = np.nonzero(bev[0])
    assert len(cell[0]) == 1
    r, c = cell[0][0], cell[1][0]
    assert bev[0, r, c] == pytest.approx(math.log1p(3) / math.log1p(256))
    assert bev[1, r, c] == pytest.approx((3.0 + 3.0) / 8.0)
    assert bev[2, r, c] == pytest.approx((1.0 + 3.0) / 8.0)
    assert bev[3, r, c] == pytest.approx(0.2)


def test_presets_and_bad_input():
    assert SensorConfig.nuscenes().height == 32 and SensorConfig.kitti().height == 64
    assert SensorConfig.nclt().fov_down == -35.0 and SensorConfig.kitti().intensity_max == 1.0
    for preset in ("nuscenes", "kitti", "nclt"):
        cfg = SensorConfig.preset(preset)
        assert (cfg.width, cfg.max_range, cfg.min_range) == (1056, 80.0, 1.0)
        assert SensorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown sensor preset"):
        SensorConfig.preset("velodyne")
    with pytest.raises(ValueError, match="fov_up"):
        SensorConfig(fov_up=-5.0, fov_down=5.0)
    with pytest.raises(ValueError, match=r"xyz must be \(N, 3\)"):
        range_image(np.zeros((4, 2)), np.zeros(4), SensorConfig())
    with pytest.raises(ValueError, match="intensity must be"):
        ndt_bev(np.zeros((4, 3)), np.zeros(3), SensorConfig())
    # An empty cloud gives empty views.
    assert not range_image(np.zeros((0, 3)), np.zeros(0), SensorConfig()).any()
    assert not ndt_bev(np.zeros((0, 3)), np.zeros(0), SensorConfig()).any()


def test_views_do_not_share_memory_across_calls_or_threads(rng):
    """The projections reuse per-thread work arrays: results must stay intact after the next
    call and be the same when clouds are projected from several threads at once."""
    from concurrent.futures import ThreadPoolExecutor

    cfg = SensorConfig.nuscenes()
    clouds = []
    for n in (30_000, 5_000, 60_000, 30_000):
        xyz = rng.uniform(-60, 60, (n, 3)).astype(np.float32)
        xyz[:, 2] *= 0.05
        clouds.append((xyz, rng.uniform(0, 255, n).astype(np.float32)))
    first = input_views(*clouds[0], cfg)
    kept = [v.copy() for v in first]
    sequential = [input_views(*c, cfg) for c in clouds]
    for a, b in zip(first, kept):
        np.testing.assert_array_equal(a, b)
    with ThreadPoolExecutor(4) as pool:
        parallel = list(pool.map(lambda c: input_views(*c, cfg), clouds * 3))
    for got, want in zip(parallel, sequential * 3):
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_every_cloud_the_decoder_can_return_projects() -> None:
    """Clouds with no point in the grid (all at the origin, all beyond the range, empty, one
    point) used to crash the NDT view (int64 sums); every view now gives zeros or a cell."""
    from test_gate import degenerate_clouds

    clouds = {name: c.xyz for name, c in degenerate_clouds(500).items()}
    clouds.update(empty=np.zeros((0, 3), np.float32), one=np.array([[5.0, 0.0, 0.0]], np.float32))
    for cfg in (SensorConfig.nuscenes(), SensorConfig.kitti()):
        for name, xyz in clouds.items():
            intensity = np.zeros(len(xyz), np.float32)
            for bev in ("ndt", "standard"):
                riv, view = input_views(xyz, intensity, cfg, bev=bev)
                assert riv.shape == (2, cfg.height, cfg.width) and np.isfinite(riv).all() and np.isfinite(view).all()
            raw = ndt_bev(xyz, intensity, cfg, raw=True)
            assert np.isfinite(raw).all()
            if name in ("at_origin", "empty"):
                assert not raw.any(), name  # no point in the BEV grid: every cell empty
