"""The input views of ``mptf_ros.projection`` in torch, for the GPU path.

The same formulas, conventions and float32/float64 choices as the numpy views, written with
torch scatter reductions (``scatter_reduce_``, ``index_add_``, ``bincount``) over the pixels and
the occupied cells, so they run unchanged on any torch device: no Python loop over points or
cells. Inputs are ``xyz (N, 3)`` and ``intensity (N,)`` tensors (or arrays) on the device that
should do the work; outputs are float32 tensors on that device.

What is bit-for-bit the numpy result and what is not:

- columns: float32 ``atan2``, with the points within ``COLUMN_EDGE_F32`` columns of an edge
  redone in float64, as ``projection._columns``: equal to the float64 formula, so to numpy;
- ranges: ``sqrt`` through float64 then rounded to float32, which is the correctly rounded
  float32 square root numpy computes (torch's own float32 ``sqrt`` on the CPU is 1 ulp off on
  ~17 % of points); so BEV rows, the ``min_range``/``max_range`` tests and RIV depths are exact;
- RIV rows: float32 ``asin`` as numpy, but torch's and numpy's float32 ``asin`` differ by an
  ulp on ~3 % of points, so a point within ~1e-5 rows of a row edge may land one row over
  (none did on the real scans in ``../shared/data``);
- NDT statistics: float64 sums of float32 values as numpy, summed in another order (atomics on
  CUDA): within ~1e-6 relative.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from mptf_ros.descriptors.projection import (
    COLUMN_EDGE_F32,
    EN_IT_MAX,
    EN_IT_MIN,
    EN_P_MAX,
    EN_P_MIN,
    EPS_IT,
    EPS_P,
    PDS_REF,
    STD_BEV_Z_MAX,
    STD_BEV_Z_MIN,
)
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "azimuth_columns_torch",
    "bev_cells_torch",
    "range_image_torch",
    "ndt_bev_torch",
    "standard_bev_torch",
    "input_views_torch",
    "azimuth_signature_torch",
]

_TWO_PI_E = 2.0 * math.pi * math.e


def _f32(c: float) -> float:
    """``c`` rounded to float32 (exactly representable, so every device uses the same constant
    numpy's ``np.float32(c)`` does)."""
    return float(np.float32(c))


def _sqrt_f32(a: torch.Tensor) -> torch.Tensor:
    """Correctly rounded float32 square root (float64 holds it exactly before the rounding)."""
    return torch.sqrt(a.double()).float()


def _columns_f64(x: torch.Tensor, y: torch.Tensor, width: int) -> torch.Tensor:
    u = torch.atan2(y.double(), x.double())
    u = (math.pi - u) * (width / (2.0 * math.pi))
    col = torch.floor(u).long()
    return torch.where(col >= width, col - width, col)  # atan2 = -pi exactly gives W


def azimuth_columns_torch(x: torch.Tensor, y: torch.Tensor, width: int, redo_all: bool | None = None) -> torch.Tensor:
    """The azimuth column of every point (int64), equal to ``projection.azimuth_columns``.

    float32 angle; points within ``COLUMN_EDGE_F32`` columns of an edge get the float64
    formula. ``redo_all`` computes the float64 columns of every point and selects (no host
    synchronisation: the default on CUDA) instead of gathering the few edge points (the default
    on the CPU, where float64 ``atan2`` of every point would cost more than the view).
    """
    if redo_all is None:
        redo_all = x.device.type != "cpu"
    u = torch.atan2(y, x)
    u = torch.sub(_f32(math.pi), u)  # float32 pi is above pi: u >= 0
    u.mul_(_f32(width / (2.0 * math.pi)))
    whole = torch.floor(u)
    col = whole.long()
    frac = u.sub_(whole).sub_(_f32(0.5)).abs_()
    edge = frac > _f32(0.5 - COLUMN_EDGE_F32)
    if redo_all:
        return torch.where(edge, _columns_f64(x, y, width), col)
    near = torch.nonzero(edge).squeeze(1)
    if near.numel():
        col[near] = _columns_f64(x[near], y[near], width)
    return col


class _Points:
    """float32 coordinates, intensity, ``x^2 + y^2`` and the shared column of one cloud."""

    def __init__(self, xyz: Any, intensity: Any, width: int, device: torch.device | str | None = None) -> None:
        xyz = torch.as_tensor(xyz, device=device)
        intensity = torch.as_tensor(intensity, device=xyz.device)
        if xyz.dim() != 2 or xyz.shape[1] != 3:
            raise ValueError(f"xyz must be (N, 3), got {tuple(xyz.shape)}")
        if tuple(intensity.shape) != (xyz.shape[0],):
            raise ValueError(f"intensity must be ({xyz.shape[0]},), got {tuple(intensity.shape)}")
        xyz = xyz.float()
        self.device = xyz.device
        self.n = int(xyz.shape[0])
        self.x, self.y, self.z = (xyz[:, i].contiguous() for i in range(3))
        self.intensity = intensity.float()
        self.rho2 = self.x * self.x
        self.rho2 += self.y * self.y
        self.col = azimuth_columns_torch(self.x, self.y, width)


def range_image_torch(xyz: Any, intensity: Any, cfg: SensorConfig) -> torch.Tensor:
    """``projection.range_image`` in torch: ``(2, H, W)`` float32 on the points' device."""
    return _range_image(_Points(xyz, intensity, cfg.width), cfg)


def _range_image(pts: _Points, cfg: SensorConfig) -> torch.Tensor:
    h, w = cfg.height, cfg.width
    npix, n = h * w, pts.n
    out = torch.zeros((2, npix), dtype=torch.float32, device=pts.device)
    if n == 0:
        return out.view(2, h, w)
    r = pts.z * pts.z
    r += pts.rho2
    r = _sqrt_f32(r)
    # v = floor((fov_up - degrees(asin(z / r))) / (fov_up - fov_down) * H) as numpy computes it;
    # r = 0 gives NaN, and such points are below min_range and dropped.
    scale = h / (cfg.fov_up - cfg.fov_down)
    pitch = torch.asin(torch.clamp(pts.z / r, -1.0, 1.0))
    pitch.mul_(_f32(-180.0 / math.pi * scale)).add_(_f32(cfg.fov_up * scale))
    pitch = torch.nan_to_num(pitch, nan=0.0)
    row = pitch.long().clamp_(0, h - 1)  # truncation: differs from floor only in (-1, 0), row 0 anyway
    dropped = r < _f32(cfg.min_range)
    pix = torch.where(dropped, npix, row * w + pts.col)  # slot npix collects the dropped points
    # Depth priority: the per-pixel minimum range, then among the points that hold it the last
    # one, as numpy's fancy assignment keeps it (deterministic on every device).
    nearest = torch.full((npix + 1,), math.inf, dtype=torch.float32, device=pts.device)
    nearest.scatter_reduce_(0, pix, r, reduce="amin")
    holds = r == nearest[pix]
    index = torch.arange(n, device=pts.device)
    winner = torch.full((npix + 1,), -1, dtype=torch.int64, device=pts.device)
    winner.scatter_reduce_(0, pix, torch.where(holds, index, -1), reduce="amax")
    depth = nearest[:npix] * _f32(1.0 / cfg.max_range)
    seen = depth < math.inf  # empty pixels hold inf
    out[0] = torch.where(seen, depth.clamp(max=1.0), 0.0)
    winner = winner[:npix]
    it = _unit_intensity(pts.intensity, cfg)
    out[1] = torch.where(winner >= 0, it[winner.clamp(min=0)], 0.0)
    return out.view(2, h, w)


def bev_cells_torch(xyz: Any, cfg: SensorConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``projection.bev_cells`` in torch: the cell ``row * W + col`` of every kept point and the
    keep mask (rho in ``[min_range, max_range)``)."""
    pts = _Points(xyz, torch.zeros(len(xyz)), cfg.width)
    cell, keep = _bev_cells(pts, cfg)
    return cell[keep], keep


def _bev_cells(pts: _Points, cfg: SensorConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell of every point (meaningless where not kept) and the keep mask."""
    rho = _sqrt_f32(pts.rho2)
    keep = (rho >= _f32(cfg.min_range)) & (rho < _f32(cfg.max_range))
    row = (rho * _f32(cfg.height / cfg.max_range)).long()  # rho >= 0: truncation floors
    row.clamp_(max=cfg.height - 1)  # float rounding just under max_range
    return row * cfg.width + pts.col, keep


class _Cells:
    """Occupied cells of the polar grid, compacted as in ``projection._Cells``: only the points
    with rho in [min_range, max_range) are kept, per-cell work runs over the K occupied cells,
    per-point work gathers through ``cid``."""

    def __init__(self, pts: _Points, cfg: SensorConfig) -> None:
        ncell = cfg.height * cfg.width
        cell, keep = _bev_cells(pts, cfg)
        self.kept = torch.nonzero(keep).squeeze(1)
        self.n = int(self.kept.numel())
        cell = cell[self.kept]
        count = torch.bincount(cell, minlength=ncell)
        self.occupied = torch.nonzero(count).squeeze(1)
        k = self.size = int(self.occupied.numel())
        remap = torch.zeros(ncell, dtype=torch.int64, device=pts.device)
        remap[self.occupied] = torch.arange(k, device=pts.device)
        self.cid = remap[cell]
        self.count = count[self.occupied].double()

    def points(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` (one per cloud point) for the kept points."""
        return values[self.kept]

    def sum(self, weights: torch.Tensor) -> torch.Tensor:
        """Per-cell sums of ``weights`` (one per kept point), float64."""
        out = torch.zeros(self.size, dtype=torch.float64, device=weights.device)
        return out.index_add_(0, self.cid, weights.double())


def ndt_bev_torch(xyz: Any, intensity: Any, cfg: SensorConfig, raw: bool = False) -> torch.Tensor:
    """``projection.ndt_bev`` in torch: ``(4, H, W)`` float32, ``[PDS_p, EN_p, PDS_it, EN_it]``;
    ``raw=True`` the statistics themselves, else the network input in [0, 1]."""
    return _ndt_bev(_Points(xyz, intensity, cfg.width), cfg, raw)


def _occupied(pts: _Points, cfg: SensorConfig) -> _Cells | None:
    """The occupied cells of the cloud, ``None`` when no point is in the grid."""
    cells = _Cells(pts, cfg) if pts.n else None
    return cells if cells is not None and cells.size else None


def _grid(cells: _Cells | None, channels: list[torch.Tensor], cfg: SensorConfig, device: torch.device) -> torch.Tensor:
    """``(C, H, W)`` float32: per-cell ``channels`` in the occupied cells, 0 elsewhere."""
    out = torch.zeros((len(channels), cfg.height * cfg.width), dtype=torch.float32, device=device)
    if cells is not None:
        out[:, cells.occupied] = torch.stack(channels).float()
    return out.view(len(channels), cfg.height, cfg.width)


def _unit_intensity(values: torch.Tensor, cfg: SensorConfig) -> torch.Tensor:
    return (values * _f32(1.0 / cfg.intensity_max)).clamp_(0.0, 1.0)


def _ndt_bev(pts: _Points, cfg: SensorConfig, raw: bool) -> torch.Tensor:
    cells = _occupied(pts, cfg)
    if cells is None:
        return _grid(None, [torch.empty(0)] * 4, cfg, pts.device)
    cid = cells.cid
    inv_count = 1.0 / cells.count
    inv_dof = torch.where(cells.count > 1, 1.0 / (cells.count - 1.0).clamp(min=1.0), 0.0)
    x, y, z = (cells.points(v) for v in (pts.x, pts.y, pts.z))
    it = _unit_intensity(cells.points(pts.intensity), cfg)

    def centred(v: torch.Tensor) -> torch.Tensor:
        # float64 cell means; float32 offsets from them keep full relative precision.
        return v - (cells.sum(v) * inv_count).float()[cid]

    dx, dy, dz, di = centred(x), centred(y), centred(z), centred(it)
    products = [a * b for a, b in ((dx, dx), (dy, dy), (dz, dz), (dx, dy), (dx, dz), (dy, dz))]
    sxx, syy, szz, sxy, sxz, syz = (cells.sum(p) * inv_dof for p in products)
    sxx, syy, szz = sxx + EPS_P, syy + EPS_P, szz + EPS_P
    # Closed-form inverse of the regularised covariance (cofactors / det), with the -1/2 of the
    # exponent and the 2 of the off-diagonal terms folded into the weights, as numpy does.
    cxx = syy * szz - syz * syz
    cxy = sxz * syz - sxy * szz
    cxz = sxy * syz - sxz * syy
    det = sxx * cxx + sxy * cxy + sxz * cxz
    inv_det = -0.5 / det
    weights = (cxx, sxx * szz - sxz * sxz, sxx * syy - sxy * sxy, 2.0 * cxy, 2.0 * cxz, 2.0 * (sxy * sxz - sxx * syz))
    expo = products[0] * (weights[0] * inv_det).float()[cid]
    for weight, product in zip(weights[1:], products[1:]):
        expo += product * (weight * inv_det).float()[cid]
    pds_p = cells.sum(torch.exp(expo))
    en_p = 0.5 * torch.log(_TWO_PI_E**3 * det)

    di2 = di * di
    var_it = cells.sum(di2) * inv_dof + EPS_IT
    pds_it = cells.sum(torch.exp(di2 * (-0.5 / var_it).float()[cid]))
    en_it = 0.5 * torch.log(_TWO_PI_E * var_it)

    channels = [pds_p, en_p, pds_it, en_it]
    if not raw:
        channels = [
            torch.log1p(pds_p) / math.log1p(PDS_REF),
            (en_p - EN_P_MIN) / (EN_P_MAX - EN_P_MIN),
            torch.log1p(pds_it) / math.log1p(PDS_REF),
            (en_it - EN_IT_MIN) / (EN_IT_MAX - EN_IT_MIN),
        ]
        channels = [c.clamp(0.0, 1.0) for c in channels]
    return _grid(cells, channels, cfg, pts.device)


def standard_bev_torch(xyz: Any, intensity: Any, cfg: SensorConfig) -> torch.Tensor:
    """``projection.standard_bev`` in torch: ``(4, H, W)`` float32 in [0, 1]."""
    return _standard_bev(_Points(xyz, intensity, cfg.width), cfg)


def _standard_bev(pts: _Points, cfg: SensorConfig) -> torch.Tensor:
    cells = _occupied(pts, cfg)
    if cells is None:
        return _grid(None, [torch.empty(0)] * 4, cfg, pts.device)
    z = cells.points(pts.z)
    z = ((z - _f32(STD_BEV_Z_MIN)) * _f32(1.0 / (STD_BEV_Z_MAX - STD_BEV_Z_MIN))).clamp_(0.0, 1.0)
    it = _unit_intensity(cells.points(pts.intensity), cfg)
    zmax = torch.zeros(cells.size, dtype=torch.float32, device=pts.device)
    zmax.scatter_reduce_(0, cells.cid, z, reduce="amax")
    count = cells.count
    occupancy = torch.clamp(torch.log1p(count) / math.log1p(PDS_REF), max=1.0)
    return _grid(cells, [occupancy, zmax, cells.sum(z) / count, cells.sum(it) / count], cfg, pts.device)


def input_views_torch(xyz: Any, intensity: Any, cfg: SensorConfig, bev: str = "ndt") -> tuple[torch.Tensor, torch.Tensor]:
    """``projection.input_views`` in torch: ``(riv (2,H,W), bev (4,H,W))`` sharing the azimuth
    computation; ``bev`` is ``ndt`` or ``standard``."""
    if bev not in ("ndt", "standard"):
        raise ValueError(f"unknown BEV kind {bev!r}; choose 'ndt' or 'standard'")
    pts = _Points(xyz, intensity, cfg.width)
    bev_view = _ndt_bev(pts, cfg, raw=False) if bev == "ndt" else _standard_bev(pts, cfg)
    return _range_image(pts, cfg), bev_view


def azimuth_signature_torch(xyz: Any, cfg: SensorConfig, width: int) -> torch.Tensor:
    """``projection.azimuth_signature`` (statistic ``mean``) in torch: ``(width,) uint8`` on
    the points' device, one byte per column, the column's mean horizontal range (255 =
    ``max_range``); points outside ``[min_range, max_range)`` ignored, empty columns 0."""
    if width <= 0:
        raise ValueError(f"signature width must be positive, got {width}")
    xyz = torch.as_tensor(xyz)
    if xyz.dim() != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got {tuple(xyz.shape)}")
    xyz = xyz.float()
    x, y, z = (xyz[:, i].contiguous() for i in range(3))
    rho2 = x * x
    rho2 += y * y
    r2 = z * z
    r2 += rho2
    keep = torch.nonzero((r2 >= _f32(cfg.min_range) ** 2) & (rho2 < _f32(cfg.max_range) ** 2)).squeeze(1)
    u = azimuth_columns_torch(x[keep], y[keep], width)
    rho = torch.sqrt(rho2[keep].double()).float().double()
    count = torch.bincount(u, minlength=width)
    total = torch.zeros(width, dtype=torch.float64, device=xyz.device).index_add_(0, u, rho)
    sig = total / count.clamp(min=1)
    return torch.round(sig * (255.0 / cfg.max_range)).clamp_(0, 255).to(torch.uint8)
