"""Scan Context: the grid, ring key, the exact shift distance (against a loop oracle) and yaw."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mptf_ros.descriptors import scan_context as sc
from mptf_ros.descriptors.projection import rotate_z


def street(rng: np.random.Generator, n_boxes: int = 25, spread: float = 40.0) -> np.ndarray:
    """Points on the walls and tops of random boxes around the origin, plus a ground disc."""
    pts = []
    for _ in range(n_boxes):
        cx, cy = rng.uniform(-spread, spread, 2)
        if math.hypot(cx, cy) < 5:
            continue
        w, d, h = rng.uniform(2, 8), rng.uniform(2, 8), rng.uniform(1, 12)
        n = 600
        u = rng.uniform(-0.5, 0.5, (n, 3)) * [w, d, h]
        face = rng.integers(0, 2, n)
        u[face == 0, 0] = np.sign(u[face == 0, 0]) * w / 2
        u[face == 1, 1] = np.sign(u[face == 1, 1]) * d / 2
        pts.append(u + [cx, cy, h / 2 - 1.8])
    r = np.sqrt(rng.uniform(1, 50**2, 3000))
    a = rng.uniform(-np.pi, np.pi, 3000)
    pts.append(np.stack([r * np.cos(a), r * np.sin(a), np.full(3000, -1.8)], axis=1))
    return np.concatenate(pts).astype(np.float32)


def loop_distance(q: np.ndarray, m: np.ndarray) -> tuple[float, int]:
    """Plain-loop oracle of the Scan Context distance."""
    s = q.shape[1]
    best = (math.inf, -1)
    for k in range(s):
        total, count = 0.0, 0
        for j in range(s):
            a, b = q[:, (j + k) % s].astype(np.float64), m[:, j].astype(np.float64)
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na > 0 and nb > 0:
                total += float(a @ b) / (na * nb)
                count += 1
        d = 1.0 - (total / count if count else 0.0)
        if d < best[0] - 1e-12:
            best = (d, k)
    return best


def test_grid_shape_heights_and_bins() -> None:
    xyz = np.array([[10.0, 0.0, 1.0], [10.5, 0.0, 3.0], [-30.0, 0.0, -1.0], [100.0, 0.0, 0.0]], dtype=np.float32)
    grid = sc.scan_context(xyz)
    assert grid.shape == (20, 60) and grid.dtype == np.float32
    # +x looks at column 30 (azimuth_columns: column 0 looks backwards); ring 10 / 4 m = 2
    assert grid[2, 30] == pytest.approx(5.0)  # max of 1 + 2 and 3 + 2
    assert grid[7, 0] == pytest.approx(1.0)  # -x, 30 m: ring 7, height -1 + 2
    assert np.count_nonzero(grid) == 2  # the point beyond 80 m is ignored
    with pytest.raises(ValueError, match="xyz"):
        sc.scan_context(np.zeros((4, 2)))


def test_distance_matches_the_loop_oracle(rng: np.random.Generator) -> None:
    a, b = sc.scan_context(street(rng)), sc.scan_context(street(rng))
    for q, m in ((a, b), (a, np.roll(a, 7, axis=1)), (b, a)):
        d, k = sc.sc_distance(q, m)
        d_ref, k_ref = loop_distance(q, m)
        assert d == pytest.approx(d_ref, abs=1e-9)
        assert k == k_ref


@pytest.mark.parametrize("sectors", [5, 17, -22, 30])
def test_rotation_gives_zero_distance_and_the_yaw(rng: np.random.Generator, sectors: int) -> None:
    xyz = street(rng)
    theta = sectors * 2 * math.pi / 60 + 0.01  # inside the sector, away from its borders
    q, m = sc.scan_context(xyz), sc.scan_context(rotate_z(xyz, theta))
    d, k = sc.sc_distance(q, m)
    assert d < 0.05
    yaw = sc.shift_to_yaw(k, 60)
    assert abs(math.remainder(yaw - theta, 2 * math.pi)) <= 2 * math.pi / 60 + 1e-9
    np.testing.assert_allclose(sc.ring_key(q), sc.ring_key(m), atol=0.15)


def test_other_places_are_far_and_ring_key_is_yaw_invariant(rng: np.random.Generator) -> None:
    xyz = street(rng)
    same, _ = sc.sc_distance(sc.scan_context(xyz), sc.scan_context(rotate_z(xyz, 1.0) + rng.normal(0, 0.05, xyz.shape).astype(np.float32)))
    other, _ = sc.sc_distance(sc.scan_context(xyz), sc.scan_context(street(rng)))
    assert same < 0.15 < other
    grid = sc.scan_context(xyz)
    np.testing.assert_allclose(sc.ring_key(grid), sc.ring_key(np.roll(grid, 13, axis=1)), rtol=1e-6)
    np.testing.assert_allclose(np.roll(sc.sector_key(grid), 13), sc.sector_key(np.roll(grid, 13, axis=1)), rtol=1e-6)


def test_quantize_round_trip_and_bad_signature(rng: np.random.Generator) -> None:
    grid = sc.scan_context(street(rng))
    sig = sc.quantize(grid)
    assert sig.dtype == np.uint8 and sig.shape == (1200,)
    np.testing.assert_allclose(sc.dequantize(sig), np.minimum(grid, 25.5), atol=0.05 + 1e-6)
    with pytest.raises(ValueError, match="1200 bytes"):
        sc.dequantize(sig[:-1])
    with pytest.raises(ValueError, match="same shape"):
        sc.sc_distance(grid, grid[:, :10])


def test_empty_scans_are_maximally_far() -> None:
    empty = np.zeros((20, 60), dtype=np.float32)
    d, _ = sc.sc_distance(empty, empty)
    assert d == 1.0


def test_batched_distances_equal_the_single_ones(rng: np.random.Generator) -> None:
    q = sc.scan_context(street(rng))
    ms = np.stack([sc.scan_context(street(rng)), np.roll(q, 9, axis=1), np.zeros_like(q)])
    dist, shift = sc.sc_distance_matrix(q[None], ms)
    for i in range(3):
        single = sc.sc_distances(q, ms[i])
        np.testing.assert_allclose(dist[0, i], single.min(), atol=1e-12)
        assert single[shift[0, i]] == pytest.approx(single.min(), abs=1e-12)
    assert shift[0, 1] == (-9) % 60  # the rolled copy: its shift
    with pytest.raises(ValueError, match="alike"):
        sc.sc_distance_matrix(q, q)
