"""The cloud gate: real and synthetic scans pass, degenerate and out-of-range clouds do not."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import SHARED_DATA, real_scan_path

from mptf_ros.gate import DEGENERATE, SPARSE, CloudGate
from mptf_ros.sensors.pointcloud import Cloud, load_scan


def _cloud(xyz: np.ndarray) -> Cloud:
    xyz = np.asarray(xyz, dtype=np.float32)
    return Cloud(xyz, np.zeros(len(xyz), np.float32))


def degenerate_clouds(n: int = 5000, seed: int = 0) -> dict[str, Cloud]:
    """The faults a gate must stop: a covered LiDAR (returns within 1-1.5 m), every point at
    the origin, every point beyond the range."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return {
        "within_1.5m": _cloud(d * rng.uniform(1.0, 1.5, (n, 1))),
        "at_origin": _cloud(np.zeros((n, 3))),
        "beyond_range": _cloud(d * rng.uniform(81.0, 200.0, (n, 1))),
    }


def _oracle(cloud: Cloud, gate: CloudGate) -> tuple[int, float, int]:
    """Valid points, extent and occupied 1 m cells by plain loops and sets."""
    kept = [p for p in cloud.xyz.astype(np.float64) if gate.min_range <= math.sqrt(float(p @ p)) < gate.max_range]
    rho = sorted(math.hypot(p[0], p[1]) for p in kept)
    cells = {(math.floor(p[0]), math.floor(p[1])) for p in kept}
    return len(kept), float(np.percentile(rho, 90)) if rho else 0.0, len(cells)


@pytest.mark.parametrize("fmt", ["kitti", "nuscenes", "nclt"])
def test_real_scans_pass(fmt: str) -> None:
    gate = CloudGate()
    result = gate.check(load_scan(real_scan_path(fmt), fmt))
    assert result.passed, result.describe(gate)


def test_real_ouster_frames_pass() -> None:
    from rosbags.highlevel import AnyReader

    from mptf_ros.sensors.pointcloud import cloud_from_msg

    gate = CloudGate()
    for name in ("os0_32_bag", "os2_128_bag"):
        bag = SHARED_DATA / "ouster" / name
        if not bag.exists():
            pytest.skip(f"{bag} not present (../shared/data absent)")
        with AnyReader([bag]) as reader:
            for conn, _, raw in reader.messages():
                result = gate.check(cloud_from_msg(reader.deserialize(raw, conn.msgtype)))
                assert result.passed, (name, result.describe(gate))


def test_synthetic_scans_pass() -> None:
    from mptf_ros.world import Town, simulate_drive

    gate = CloudGate()
    for sensor in ("nuscenes", "kitti"):
        for frame in simulate_drive(Town.generate(11), sensor, frames=3, stride=40, traffic=False):
            result = gate.check(_cloud(frame.xyz))
            assert result.passed, (sensor, result.describe(gate))


def test_degenerate_and_out_of_range_clouds_are_refused() -> None:
    gate = CloudGate()
    kinds = degenerate_clouds()
    reasons = {name: gate.check(c).reason for name, c in kinds.items()}
    assert reasons == {"within_1.5m": DEGENERATE, "at_origin": SPARSE, "beyond_range": SPARSE}
    blocked = gate.check(kinds["within_1.5m"])
    assert blocked.valid_points == 5000 and blocked.extent_m < 1.6 and blocked.occupied_cells < 30
    assert "degenerate" in blocked.describe(gate) and "min_extent" in blocked.describe(gate)
    assert gate.check(_cloud(np.zeros((0, 3)))).reason == SPARSE


def test_measures_match_a_loop_oracle(rng: np.random.Generator) -> None:
    gate = CloudGate(min_points=10, min_extent=0.0, min_occupied_cells=0)
    strict = CloudGate(min_points=10, min_extent=1e3 - 1, min_occupied_cells=0, max_range=1e3)
    for scale in (3.0, 30.0, 120.0):
        cloud = _cloud(rng.normal(0, scale, (3000, 3)))
        valid, _, cells = _oracle(cloud, gate)
        result = gate.check(cloud)
        assert (result.valid_points, result.occupied_cells) == (valid, cells)
        # the extent is only measured for a degenerate verdict: ask a gate that refuses all
        far = strict.check(cloud)
        _, extent_big, _ = _oracle(cloud, strict)
        assert far.reason == DEGENERATE and far.extent_m == pytest.approx(extent_big, rel=1e-4)
    with pytest.raises(ValueError, match="min_extent"):
        CloudGate(min_extent=float("nan"))
