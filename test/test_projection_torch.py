"""The torch views against the numpy views: same columns, rows and occupied cells,
values within 1e-4 relative, on every real scan in ../shared/data and on random clouds.
CUDA-marked cases run the same comparisons on the GPU and skip without one."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SHARED_DATA

from mptf_ros.descriptors.projection import azimuth_columns, bev_cells, input_views, ndt_bev, range_image, standard_bev
from mptf_ros.descriptors.projection_torch import (
    azimuth_columns_torch,
    azimuth_signature_torch,
    bev_cells_torch,
    input_views_torch,
    ndt_bev_torch,
    range_image_torch,
    standard_bev_torch,
)
from mptf_ros.descriptors.signature import azimuth_signature
from mptf_ros.sensors.pointcloud import cloud_from_msg, load_scan
from mptf_ros.sensors.sensor_config import SensorConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CUDA = pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")])
DEVICES = ["cpu", CUDA]

SCAN_FILES = [
    ("kitti", "kitti00/velodyne/000000.bin"),
    ("kitti", "kitti00/velodyne/000005.bin"),
    ("kitti", "kitti00/velodyne/000015.bin"),
    ("nuscenes", "nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"),
    ("nclt", "nclt/velodyne_sync/1326652795280148.bin"),
]
# The Ouster frames' own geometry: OS0-32 sees +-45 deg, OS2-128 +-11.25 deg (1024 columns, but
# the views keep the model's 1056); intensity is the signal in photon counts.
OUSTER_BAGS = {
    "os0_32_bag": SensorConfig(name="os0_32", height=32, fov_up=45.0, fov_down=-45.0, intensity_max=1000.0),
    "os2_128_bag": SensorConfig(name="os2_128", height=128, fov_up=11.25, fov_down=-11.25, max_range=200.0, intensity_max=1000.0),
}
ROW_EDGE = 1e-5  # rows: float32 asin differs between libraries by an ulp, so within this of an edge either row is right
COLUMN_EDGE = 1e-9  # columns on the GPU: CUDA's float64 atan2 may differ from glibc's by an ulp


def _ouster_cloud(bag: str):
    path = SHARED_DATA / "ouster" / bag
    if not path.exists():
        pytest.skip(f"{path} not present (../shared/data absent)")
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        (conn,) = [c for c in reader.connections if c.topic == "/ouster/points"]
        ((_, _, raw),) = list(reader.messages(connections=[conn]))
        return cloud_from_msg(reader.deserialize(raw, conn.msgtype))


def _ambiguous(xyz: np.ndarray, cfg: SensorConfig, device: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where numpy and torch may legitimately differ: the points within float rounding of a
    bin edge (RIV rows everywhere; columns on the GPU only, the CPU's equal glibc's), and the
    RIV pixels and BEV cells (with their neighbours) those points could fall into.
    Returns (points on a column edge, pixel mask, cell mask)."""
    p = xyz.astype(np.float64)
    h, w = cfg.height, cfg.width
    u = (math.pi - np.arctan2(p[:, 1], p[:, 0])) / (2 * math.pi) * w
    on_column_edge = (np.abs(u - np.round(u)) < COLUMN_EDGE) if device != "cpu" else np.zeros(len(p), bool)
    col = azimuth_columns(xyz, w)
    r = np.linalg.norm(p, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        pitch = np.degrees(np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0)))
    v = (cfg.fov_up - pitch) / (cfg.fov_up - cfg.fov_down) * h
    in_riv = r >= cfg.min_range
    near = in_riv & ((np.abs(v - np.round(v)) < ROW_EDGE) | on_column_edge)
    pixels = np.zeros((h, w), dtype=bool)
    rows = np.clip(np.floor(v[near]).astype(int), 0, h - 1)
    cells = np.zeros((h, w), dtype=bool)
    rho = np.hypot(p[:, 0], p[:, 1])
    bev_rows = np.clip(np.floor(rho[on_column_edge] / cfg.max_range * h).astype(int), 0, h - 1)
    for d in (-1, 0, 1):
        for du in (-1, 0, 1):
            pixels[np.clip(rows + d, 0, h - 1), (col[near] + du) % w] = True
            cells[np.clip(bev_rows + d, 0, h - 1), (col[on_column_edge] + du) % w] = True
    return on_column_edge, pixels, cells.ravel()


def _close(a: np.ndarray, b: np.ndarray) -> None:
    # 1e-4 relative; the entropies cross zero, so with an absolute floor far below their scale.
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)


def assert_views_agree(xyz: np.ndarray, intensity: np.ndarray, cfg: SensorConfig, device: str = "cpu") -> int:
    """Columns, BEV cells, occupied pixels and cells and every value of the torch views equal the
    numpy views, away from the points within float rounding of a bin edge (see _ambiguous);
    returns the number of occupied BEV cells."""
    xt = torch.from_numpy(xyz).to(device)
    it = torch.from_numpy(intensity).to(device)
    on_edge, pixel_ok, cell_ok = _ambiguous(xyz, cfg, device)
    pixel_ok, cell_ok = ~pixel_ok, ~cell_ok
    assert on_edge.mean() < 0.01 if len(xyz) > 1000 else True
    cols = azimuth_columns_torch(xt[:, 0], xt[:, 1], cfg.width).cpu().numpy()
    np.testing.assert_array_equal(cols[~on_edge], azimuth_columns(xyz, cfg.width)[~on_edge])
    cell_np, keep_np = bev_cells(xyz, cfg)
    cell_t, keep_t = bev_cells_torch(xt, cfg)
    np.testing.assert_array_equal(keep_t.cpu().numpy(), keep_np)
    np.testing.assert_array_equal(cell_t.cpu().numpy()[~on_edge[keep_np]], cell_np[~on_edge[keep_np]])

    riv = range_image(xyz, intensity, cfg).copy()
    riv_t = range_image_torch(xt, it, cfg).cpu().numpy()
    differ = (riv != riv_t).any(axis=0)
    assert not (differ & pixel_ok).any(), f"{int((differ & pixel_ok).sum())} RIV pixels differ away from bin edges"
    np.testing.assert_array_equal(riv_t[0][pixel_ok] > 0, riv[0][pixel_ok] > 0)
    _close(riv[:, pixel_ok], riv_t[:, pixel_ok])

    occupied = np.zeros(cfg.height * cfg.width, dtype=bool)
    occupied[cell_np] = True
    for raw in (True, False):
        bev_t = ndt_bev_torch(xt, it, cfg, raw=raw).cpu().numpy().reshape(4, -1)
        bev = ndt_bev(xyz, intensity, cfg, raw=raw).reshape(4, -1)
        np.testing.assert_array_equal(bev[0] > 0, occupied)  # a cell's density is > 0
        np.testing.assert_array_equal(bev_t[0][cell_ok] > 0, occupied[cell_ok])
        _close(bev[:, cell_ok], bev_t[:, cell_ok])
    std = standard_bev(xyz, intensity, cfg).reshape(4, -1)
    _close(std[:, cell_ok], standard_bev_torch(xt, it, cfg).cpu().numpy().reshape(4, -1)[:, cell_ok])
    for kind in ("ndt", "standard"):
        (riv_v, bev_v), (riv_vt, bev_vt) = input_views(xyz, intensity, cfg, bev=kind), input_views_torch(xt, it, cfg, bev=kind)
        _close(riv_v[:, pixel_ok], riv_vt.cpu().numpy()[:, pixel_ok])
        _close(bev_v.reshape(4, -1)[:, cell_ok], bev_vt.cpu().numpy().reshape(4, -1)[:, cell_ok])
    sig = azimuth_signature(xyz, cfg, width=360)
    sig_t = azimuth_signature_torch(xt, cfg, 360).cpu().numpy()
    if device == "cpu" or not on_edge.any():  # a point moving column moves a mean
        assert np.abs(sig.astype(int) - sig_t.astype(int)).max(initial=0) <= 1  # a mean on a .5 may round either way
    return int(occupied.sum())


@pytest.mark.parametrize("fmt,rel", SCAN_FILES, ids=[Path(r).name for _, r in SCAN_FILES])
@pytest.mark.parametrize("device", DEVICES)
def test_views_agree_on_real_scans(fmt, rel, device):
    path = SHARED_DATA / rel
    if not path.exists():
        pytest.skip(f"real scan {path} not present (../shared/data absent)")
    cloud = load_scan(path, fmt)
    assert assert_views_agree(cloud.xyz, cloud.intensity, SensorConfig.preset(fmt), device) > 1000


@pytest.mark.parametrize("bag", sorted(OUSTER_BAGS))
@pytest.mark.parametrize("device", DEVICES)
def test_views_agree_on_real_ouster_frames(bag, device):
    cloud = _ouster_cloud(bag)
    assert assert_views_agree(cloud.xyz, cloud.intensity, OUSTER_BAGS[bag], device) > 1000


SMALL = SensorConfig(height=16, width=96, fov_up=10.0, fov_down=-20.0, max_range=40.0, min_range=1.0)


@pytest.mark.parametrize("device", DEVICES)
def test_views_agree_on_random_clouds(device):
    rng = np.random.default_rng(7)
    for seed in range(3):
        n = 4000
        centres = rng.uniform(-30, 30, size=(40, 3)) * np.array([1, 1, 0.1])
        xyz = centres[rng.integers(0, 40, n)] + rng.normal(scale=0.4, size=(n, 3))
        xyz = np.vstack([xyz, rng.uniform(-45, 45, size=(800, 3))]).astype(np.float32)
        intensity = rng.uniform(0, 300, size=len(xyz)).astype(np.float32)  # some above max: clipped
        assert assert_views_agree(xyz, intensity, SMALL, device) > 100, seed
    # A street-sized cloud on the KITTI grid.
    from mptf_ros.bench.preprocess import synthetic_cloud

    xyz, intensity = synthetic_cloud(60_000, seed=3)
    assert assert_views_agree(xyz, intensity, SensorConfig.kitti(), device) > 5000


@pytest.mark.parametrize("device", DEVICES)
def test_edge_cases(device):
    cfg = SMALL
    empty = np.zeros((0, 3), np.float32)
    assert_views_agree(empty, np.zeros(0, np.float32), cfg, device)
    assert not range_image_torch(torch.zeros((0, 3)), torch.zeros(0), cfg).any()
    # Every point at the origin: below min_range, dropped everywhere.
    origin = np.zeros((50, 3), np.float32)
    assert_views_agree(origin, np.ones(50, np.float32), cfg, device)
    assert not input_views_torch(torch.from_numpy(origin), torch.ones(50), cfg)[0].any()
    # Beyond max_range: no BEV cell, range clipped to 1 in the RIV.
    rng = np.random.default_rng(1)
    az = rng.uniform(-math.pi, math.pi, 200)
    far = np.stack([60 * np.cos(az), 60 * np.sin(az), rng.uniform(-3, 3, 200)], axis=1).astype(np.float32)
    assert assert_views_agree(far, np.full(200, 9.0, np.float32), cfg, device) == 0
    assert (range_image_torch(torch.from_numpy(far), torch.zeros(200), cfg)[0].amax() == 1.0).item()
    # One point per cell (N = 1: zero covariance, only the regulariser) in every cell.
    row, col = np.meshgrid(np.arange(cfg.height), np.arange(cfg.width), indexing="ij")
    rho = (row.ravel() + 0.5) * cfg.max_range / cfg.height
    theta = math.pi - (col.ravel() + 0.5) * 2 * math.pi / cfg.width
    one = np.stack([rho * np.cos(theta), rho * np.sin(theta), np.full(rho.size, -1.5)], axis=1).astype(np.float32)
    one = one[np.hypot(one[:, 0], one[:, 1]) >= cfg.min_range]
    occupied = assert_views_agree(one, np.linspace(0, 255, len(one), dtype=np.float32), cfg, device)
    assert occupied == len(one)
    # Points on column edges (the axes and diagonals) and exact duplicates with other intensities
    # (a depth tie: numpy keeps the last point, so must torch).
    edges = np.array([[5, 0, 0], [-5, 0, 0], [0, 5, 0], [0, -5, 0], [3, 3, 0], [-3, 3, 1], [3, -3, -1], [-3, -3, 0],
                      [7.3, 2.1, 0.5], [-4.2, 6.6, -1.0], [12.5, -20.25, 1.5]], np.float32)
    dup = np.vstack([edges, edges, edges])
    assert_views_agree(dup, np.arange(len(dup), dtype=np.float32), cfg, device)


def test_views_stay_on_the_input_device_and_refuse_bad_shapes():
    cfg = SMALL
    riv, bev = input_views_torch(torch.ones((10, 3)) * 5, torch.ones(10), cfg)
    assert riv.shape == (2, 16, 96) and bev.shape == (4, 16, 96)
    assert riv.dtype == bev.dtype == torch.float32 and riv.device.type == "cpu"
    with pytest.raises(ValueError, match=r"xyz must be \(N, 3\)"):
        range_image_torch(torch.ones((10, 2)), torch.ones(10), cfg)
    with pytest.raises(ValueError, match=r"intensity must be \(10,\)"):
        ndt_bev_torch(torch.ones((10, 3)), torch.ones(9), cfg)
    with pytest.raises(ValueError, match="unknown BEV kind"):
        input_views_torch(torch.ones((10, 3)), torch.ones(10), cfg, bev="polar")


def test_float64_column_redo_of_every_point_equals_the_gathered_redo():
    # The CUDA default (select between float32 and float64 columns, no host sync) and the CPU
    # default (gather the edge points) give the same columns, on the points numpy finds hardest.
    rng = np.random.default_rng(3)
    grid = np.round(rng.uniform(-40, 40, size=(20000, 2)) / 0.005) * 0.005  # NCLT-like quantisation
    xy = torch.from_numpy(grid.astype(np.float32))
    a = azimuth_columns_torch(xy[:, 0], xy[:, 1], 1056, redo_all=True)
    b = azimuth_columns_torch(xy[:, 0], xy[:, 1], 1056, redo_all=False)
    assert torch.equal(a, b)
    np.testing.assert_array_equal(a.numpy(), azimuth_columns(np.c_[grid, np.zeros(len(grid))].astype(np.float32), 1056))

