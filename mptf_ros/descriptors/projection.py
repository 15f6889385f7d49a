"""The two input views of MPTF-Net: the range image (RIV) and the polar NDT bird's-eye view.

Both views share one azimuth column function, so column ``w`` of the range image and column
``w`` of the BEV look in the same direction (the paper's azimuth alignment). Everything here
is vectorised numpy: scatter reductions with ``np.bincount``, no Python loop over points or
cells.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np

from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "azimuth_columns",
    "range_image",
    "ndt_bev",
    "standard_bev",
    "bev_cells",
    "EPS_P",
    "EPS_IT",
    "rotate_z",
    "input_views",
]

#: Covariance regularisation of the geometric NDT statistics (m^2).
EPS_P = 0.01
#: Variance regularisation of the intensity statistics (intensity in [0, 1]).
EPS_IT = 1e-4

_TWO_PI_E = 2.0 * math.pi * math.e
# Points within this many columns of a column edge get their column from float64 arithmetic.
COLUMN_EDGE_F32 = 2e-3


def azimuth_columns(xyz: np.ndarray, width: int) -> np.ndarray:
    """Column of every point, shared by both views: ``floor((pi - atan2(y, x)) / 2pi * W) mod W``.

    Column 0 looks backwards (-x) and columns grow clockwise seen from above, so rotating a
    cloud by +theta about z moves its columns by ``-theta * W / 2pi``. int64 result.
    """
    xyz = np.asarray(xyz)
    return _columns(_f32(xyz[:, 0]), _f32(xyz[:, 1]), width).astype(np.int64)


def _columns(x: np.ndarray, y: np.ndarray, width: int) -> np.ndarray:
    """The azimuth columns of float32 coordinates, as the float64 formula gives them.

    The angle is computed in float32 (vectorised; numpy's float64 atan2 is ~10x slower), which
    is off by at most ~3e-4 columns; the few points within 2e-3 columns of an edge are redone in
    float64, so every column equals the float64 result (quantised NCLT coordinates put many
    points near edges). intp, in this thread's scratch: valid until the next call (callers that
    keep it copy it).
    """
    n = x.size
    u = np.arctan2(y, x, out=_scratch.get("col_angle", n, np.float32))
    np.subtract(np.float32(np.pi), u, out=u)  # float32 pi is above pi: u >= 0
    u *= np.float32(width / (2.0 * np.pi))
    whole = np.floor(u, out=_scratch.get("col_whole", n, np.float32))
    col = _scratch.get("col", n, np.intp)  # intp: the views add it to intp pixel indices
    np.copyto(col, whole, casting="unsafe")
    u -= whole
    u -= np.float32(0.5)
    edge = np.greater(np.abs(u, out=u), np.float32(0.5 - COLUMN_EDGE_F32), out=_scratch.get("col_edge", n, np.bool_))
    near = np.flatnonzero(edge)
    if near.size:
        redo = _columns_f64(x[near], y[near], width)
        redo[redo >= width] -= width  # atan2 = -pi exactly gives W (only ever next to an edge)
        col[near] = redo
    return col


def _columns_f64(x: np.ndarray, y: np.ndarray, width: int) -> np.ndarray:
    u = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    np.subtract(np.pi, u, out=u)
    u *= width / (2.0 * np.pi)
    return np.floor(u, out=u).astype(np.int32)


def _f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


class _Scratch(threading.local):
    """Per-thread work arrays reused from cloud to cloud.

    A fresh multi-megabyte numpy array is paid for in page faults when first written, and on
    virtual machines those cost more than the arithmetic (the projections ran ~25% faster with
    glibc told to keep freed memory). Arrays up to ``MAX_POINTS`` long are kept per name.
    """

    MAX_POINTS = 1 << 21

    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, n: int, dtype: Any) -> np.ndarray:
        if n > self.MAX_POINTS:
            return np.empty(n, dtype)
        a = self.arrays.get(name)
        if a is None or a.size < n or a.dtype != dtype:
            a = np.empty(max(n, 1024, 0 if a is None else a.size + a.size // 2), dtype)
            self.arrays[name] = a
        return a[:n]


_scratch = _Scratch()


def rotate_z(xyz: np.ndarray, theta: float) -> np.ndarray:
    """``xyz`` rotated by ``theta`` radians about z (counter-clockwise seen from above)."""
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float64)
    return (xyz.astype(np.float64) @ rot.T).astype(xyz.dtype)


class _Points:
    """Contiguous float32 coordinates, ``x^2 + y^2`` and the shared azimuth column of one cloud
    (in this thread's scratch arrays: valid until the next cloud)."""

    def __init__(self, xyz: np.ndarray, intensity: np.ndarray, width: int) -> None:
        xyz, intensity = _check_points(xyz, intensity)
        n = self.n = int(xyz.shape[0])
        self.x, self.y, self.z = (_scratch.get(name, n, np.float32) for name in "xyz")
        for i, a in enumerate((self.x, self.y, self.z)):
            np.copyto(a, xyz[:, i], casting="unsafe")
        self.intensity = _scratch.get("intensity", n, np.float32)
        np.copyto(self.intensity, intensity, casting="unsafe")
        self.rho2 = np.multiply(self.x, self.x, out=_scratch.get("rho2", n, np.float32))
        self.rho2 += np.multiply(self.y, self.y, out=_scratch.get("y2", n, np.float32))
        self.col = _columns(self.x, self.y, width)


def range_image(xyz: np.ndarray, intensity: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """Range image view, ``(2, H, W)`` float32: [range / max_range, intensity / intensity_max].

    Points nearer than ``min_range`` are dropped; rows outside the field of view are clipped
    into the edge rows; the nearest point wins a pixel; empty pixels are 0.
    """
    return _range_image(_Points(xyz, intensity, cfg.width), cfg)


def _range_image(pts: _Points, cfg: SensorConfig) -> np.ndarray:
    h, w = cfg.height, cfg.width
    npix, n = h * w, pts.n
    out = np.zeros((2, npix + 1), dtype=np.float32)  # the last slot collects dropped points
    if n == 0:
        return out[:, :npix].reshape(2, h, w)
    r = np.multiply(pts.z, pts.z, out=_scratch.get("riv_r", n, np.float32))
    r += pts.rho2
    np.sqrt(r, out=r)
    # v = floor((fov_up - degrees(asin(z / r))) / (fov_up - fov_down) * H), in one affine map.
    # r = 0 gives NaN here; such points are below min_range and dropped below.
    pitch = _scratch.get("riv_pitch", n, np.float32)
    pix = _scratch.get("riv_pix", n, np.intp)
    with np.errstate(invalid="ignore", divide="ignore"):
        np.divide(pts.z, r, out=pitch)
        np.clip(pitch, -1.0, 1.0, out=pitch)
        np.arcsin(pitch, out=pitch)
        scale = h / (cfg.fov_up - cfg.fov_down)
        pitch *= np.float32(-180.0 / np.pi * scale)
        pitch += np.float32(cfg.fov_up * scale)
        # Truncation instead of floor only differs in (-1, 0), which the clip maps to row 0 anyway.
        np.copyto(pix, pitch, casting="unsafe")
    np.clip(pix, 0, h - 1, out=pix)
    pix *= w
    pix += pts.col
    dropped = np.less(r, np.float32(cfg.min_range), out=_scratch.get("riv_mask", n, np.bool_))
    np.putmask(pix, dropped, npix)
    # Depth priority without a sort: the per-pixel minimum range, then the points that hold it.
    nearest = _scratch.get("riv_nearest", npix + 1, np.float32)
    nearest.fill(np.inf)
    np.minimum.at(nearest, pix, r)
    held = np.take(nearest, pix, out=pitch, mode="clip")
    win = np.flatnonzero(np.equal(r, held, out=dropped))
    # Dense passes over the pixels (boolean indexing is several times slower): empty pixels
    # hold inf, clipped to 1 and then zeroed by the mask.
    depth = out[0, :npix]
    np.multiply(nearest[:npix], np.float32(1.0 / cfg.max_range), out=depth)
    seen = np.less(depth, np.inf, out=_scratch.get("riv_seen", npix, np.bool_))
    np.minimum(depth, 1.0, out=depth)
    np.multiply(depth, seen, out=depth)
    it = pts.intensity[win] * np.float32(1.0 / cfg.intensity_max)
    out[1][pix[win]] = np.clip(it, 0.0, 1.0, out=it)
    return out[:, :npix].reshape(2, h, w)


def bev_cells(xyz: np.ndarray, cfg: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Polar BEV cell index ``row * W + col`` of every kept point, and the keep mask.

    Row ``floor(rho / max_range * H)`` with ``rho = hypot(x, y)``; points with rho outside
    ``[min_range, max_range)`` are dropped.
    """
    cell = _bev_cells(_Points(xyz, np.zeros(len(xyz), np.float32), cfg.width), cfg)
    keep = cell < cfg.height * cfg.width
    return cell[keep], keep


def _bev_cells(pts: _Points, cfg: SensorConfig) -> np.ndarray:
    """Cell of every point (scratch); points outside [min_range, max_range) get the spare cell H * W."""
    n = pts.n
    rho = np.sqrt(pts.rho2, out=_scratch.get("bev_rho", n, np.float32))
    dropped = np.less(rho, np.float32(cfg.min_range), out=_scratch.get("bev_mask", n, np.bool_))
    dropped |= rho >= np.float32(cfg.max_range)
    rho *= np.float32(cfg.height / cfg.max_range)
    row = _scratch.get("bev_cell", n, np.intp)
    np.copyto(row, rho, casting="unsafe")  # rho >= 0: truncation floors
    np.minimum(row, cfg.height - 1, out=row)  # float rounding just under max_range
    row *= cfg.width
    row += pts.col
    np.putmask(row, dropped, cfg.height * cfg.width)
    return row


class _Cells:
    """Occupied cells of a polar grid, compacted: per-cell work runs over the K occupied cells
    only (index K is a spare slot for dropped points), per-point work gathers through ``cid``.

    When many points are dropped (a nuScenes scan has 23% of them on the ego vehicle), the
    kept points are compacted too: ``points`` gives a per-point array for them, ``n`` of them.
    """

    def __init__(self, pts: _Points, cfg: SensorConfig) -> None:
        ncell = cfg.height * cfg.width
        cell = _bev_cells(pts, cfg)
        count = np.bincount(cell, minlength=ncell + 1)
        self.kept: np.ndarray | None = None
        if count[ncell] > pts.n // 8:
            self.kept = np.flatnonzero(cell < ncell)
            cell = np.take(cell, self.kept, out=_scratch.get("bev_cell_kept", self.kept.size, np.intp), mode="clip")
        self.n = cell.size
        count[ncell] = 0
        self.occupied = np.flatnonzero(count > 0)  # a bool mask: several times faster than int64
        k = self.occupied.size
        remap = _scratch.get("bev_remap", ncell + 1, np.intp)  # intp: bincount and gathers take it as is
        remap.fill(k)
        remap[self.occupied] = np.arange(k)
        self.cid = np.take(remap, cell, out=_scratch.get("bev_cid", self.n, np.intp), mode="clip")
        self.size = k + 1
        self.count = count[self.occupied].astype(np.float64)
        self.count.resize(self.size, refcheck=False)  # the spare slot counts 0

    def points(self, name: str, values: np.ndarray) -> np.ndarray:
        """``values`` (one per cloud point) for the points ``cid`` describes."""
        if self.kept is None:
            return values
        return np.take(values, self.kept, out=_scratch.get(name, self.n, values.dtype), mode="clip")

    def sum(self, weights: np.ndarray) -> np.ndarray:
        """Per-cell sums of ``weights`` (one per point), float64."""
        if weights.dtype != np.float64:
            # bincount would convert into a fresh array (page faults): convert into scratch
            wide = _scratch.get("cells_sum", self.n, np.float64)
            np.copyto(wide, weights)
            weights = wide
        sums = np.bincount(self.cid, weights, self.size)
        # numpy gives int64 zeros for empty weights (a cloud with no point in the grid)
        return sums if sums.dtype == np.float64 else sums.astype(np.float64)


# Fixed monotonic maps of the raw NDT statistics to [0, 1] (raw=False). Entropy bounds: the
# smallest possible value (a zero covariance, only the regulariser left) maps to 0, and a
# generous upper bound to 1; densities are compressed by log1p against a cell of 256 points.
EN_P_MIN = 0.5 * math.log(_TWO_PI_E**3 * EPS_P**3)  # -2.64: a single point (S = 0)
EN_P_MAX = 0.5 * math.log(_TWO_PI_E**3 * 25.0**3)  # 9.09: a cell spread with 5 m std on each axis
EN_IT_MIN = 0.5 * math.log(_TWO_PI_E * EPS_IT)  # -3.19
EN_IT_MAX = 0.5 * math.log(_TWO_PI_E * (0.25 + EPS_IT))  # 0.73: the largest variance in [0, 1]
PDS_REF = 256.0


def ndt_bev(xyz: np.ndarray, intensity: np.ndarray, cfg: SensorConfig, raw: bool = False) -> np.ndarray:
    """Polar NDT bird's-eye view, ``(4, H, W)`` float32, channels ``[PDS_p, EN_p, PDS_it, EN_it]``.

    Per cell with N points: mean and covariance (denominator N-1, zero for N = 1), regularised
    by ``EPS_P * I``; ``EN = 0.5 ln((2 pi e)^3 det S')``; ``PDS = sum_j exp(-0.5 d_j^T S'^-1 d_j)``.
    The same in one dimension for intensity / intensity_max with ``EPS_IT``. ``raw=True`` gives
    these numbers; ``raw=False`` the network input, each channel mapped to [0, 1] (empty cells 0):
    PDS by ``log1p(PDS) / log1p(256)``, EN linearly from its smallest possible value to a fixed
    upper bound (``EN_*_MIN``, ``EN_*_MAX``), clipped.
    """
    return _ndt_bev(_Points(xyz, intensity, cfg.width), cfg, raw)


def _ndt_bev(pts: _Points, cfg: SensorConfig, raw: bool) -> np.ndarray:
    h, w = cfg.height, cfg.width
    n = pts.n
    out = np.zeros((4, h * w), dtype=np.float32)
    if n == 0:
        return out.reshape(4, h, w)
    cells = _Cells(pts, cfg)
    cid, n = cells.cid, cells.n
    inv_count = np.divide(1.0, cells.count, out=np.zeros(cells.size), where=cells.count > 0)
    inv_dof = np.divide(1.0, cells.count - 1.0, out=np.zeros(cells.size), where=cells.count > 1)
    x, y, z = (cells.points(f"ndt_{name}", v) for name, v in (("x", pts.x), ("y", pts.y), ("z", pts.z)))
    it = cells.points("ndt_intensity", pts.intensity)
    it = np.multiply(it, np.float32(1.0 / cfg.intensity_max), out=_scratch.get("ndt_it", n, np.float32))
    np.clip(it, 0.0, 1.0, out=it)

    def centred(name: str, v: np.ndarray) -> np.ndarray:
        # Centre on the cell mean before second moments (stability): float64 means, and the
        # small offsets keep full relative precision in float32.
        mean = cells.sum(v)
        mean *= inv_count
        d = np.take(mean.astype(np.float32), cid, out=_scratch.get(name, n, np.float32), mode="clip")
        return np.subtract(v, d, out=d)

    dx, dy, dz, di = centred("ndt_dx", x), centred("ndt_dy", y), centred("ndt_dz", z), centred("ndt_di", it)
    # The six products make both the covariance and, below, the Mahalanobis exponent. float32
    # (offsets from the cell mean keep full relative precision) halves their memory traffic;
    # bincount sums them in float64.
    pairs = ((dx, dx), (dy, dy), (dz, dz), (dx, dy), (dx, dz), (dy, dz))
    products = [np.multiply(a, b, out=_scratch.get(f"ndt_p{i}", n, np.float32)) for i, (a, b) in enumerate(pairs)]
    sxx, syy, szz, sxy, sxz, syz = (cells.sum(p) * inv_dof for p in products)
    sxx += EPS_P
    syy += EPS_P
    szz += EPS_P
    # Closed-form inverse of the symmetric 3x3 regularised covariance (cofactors / det); the
    # -1/2 of the Gaussian exponent and the 2 of the off-diagonal terms are folded in.
    cxx = syy * szz - syz * syz
    cxy = sxz * syz - sxy * szz
    cxz = sxy * syz - sxz * syy
    det = sxx * cxx + sxy * cxy + sxz * cxz
    inv_det = -0.5 / det
    weights = (
        cxx,
        sxx * szz - sxz * sxz,
        sxx * syy - sxy * sxy,
        2.0 * cxy,
        2.0 * cxz,
        2.0 * (sxy * sxz - sxx * syz),
    )
    gathered = _scratch.get("ndt_gather", n, np.float32)
    for weight, product in zip(weights, products):
        weight *= inv_det
        product *= np.take(weight.astype(np.float32), cid, out=gathered, mode="clip")
    expo = products[0]
    for product in products[1:]:
        expo += product
    pds_p = cells.sum(np.exp(expo, out=expo))
    en_p = 0.5 * np.log(_TWO_PI_E**3 * det)

    var_it = cells.sum(np.multiply(di, di, out=expo)) * inv_dof
    var_it += EPS_IT
    expo *= np.take((-0.5 / var_it).astype(np.float32), cid, out=gathered, mode="clip")
    pds_it = cells.sum(np.exp(expo, out=expo))
    en_it = 0.5 * np.log(_TWO_PI_E * var_it)

    if not raw:
        pds_p = np.log1p(pds_p) / math.log1p(PDS_REF)
        pds_it = np.log1p(pds_it) / math.log1p(PDS_REF)
        en_p = (en_p - EN_P_MIN) / (EN_P_MAX - EN_P_MIN)
        en_it = (en_it - EN_IT_MIN) / (EN_IT_MAX - EN_IT_MIN)
    k = cells.size - 1
    for channel, values in enumerate((pds_p, en_p, pds_it, en_it)):
        values = values[:k]
        if not raw:
            np.clip(values, 0.0, 1.0, out=values)
        out[channel][cells.occupied] = values
    return out.reshape(4, h, w)


# Height window of the Std. BEV z channels, relative to the sensor (m).
STD_BEV_Z_MIN, STD_BEV_Z_MAX = -3.0, 5.0


def standard_bev(xyz: np.ndarray, intensity: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """The paper ablation's "Std. BEV" on the same polar grid, ``(4, H, W)`` float32 in [0, 1]:
    [occupancy count (log1p against 256), max z, mean z, mean intensity]; z mapped from
    [-3, 5] m relative to the sensor; empty cells 0."""
    return _standard_bev(_Points(xyz, intensity, cfg.width), cfg)


def _standard_bev(pts: _Points, cfg: SensorConfig) -> np.ndarray:
    h, w = cfg.height, cfg.width
    out = np.zeros((4, h * w), dtype=np.float32)
    if pts.n == 0:
        return out.reshape(4, h, w)
    cells = _Cells(pts, cfg)
    z = cells.points("std_z", pts.z)
    z = np.clip((z - np.float32(STD_BEV_Z_MIN)) * np.float32(1.0 / (STD_BEV_Z_MAX - STD_BEV_Z_MIN)), 0.0, 1.0)
    it = np.clip(cells.points("std_intensity", pts.intensity) * np.float32(1.0 / cfg.intensity_max), 0.0, 1.0)
    k = cells.size - 1
    count = cells.count[:k]
    zmax = np.zeros(cells.size, dtype=np.float32)
    np.maximum.at(zmax, cells.cid, z)
    occ = cells.occupied
    out[0][occ] = np.minimum(np.log1p(count) / math.log1p(PDS_REF), 1.0)
    out[1][occ] = zmax[:k]
    out[2][occ] = cells.sum(z)[:k] / count
    out[3][occ] = cells.sum(it)[:k] / count
    return out.reshape(4, h, w)


def input_views(xyz: np.ndarray, intensity: np.ndarray, cfg: SensorConfig, bev: str = "ndt") -> tuple[np.ndarray, np.ndarray]:
    """Both network inputs of one cloud, ``(riv (2,H,W), bev (4,H,W))``, sharing the azimuth
    computation. ``bev`` is ``ndt`` (the paper's NDT-BEV) or ``standard`` (the ablation)."""
    pts = _Points(xyz, intensity, cfg.width)
    if bev == "ndt":
        bev_view = _ndt_bev(pts, cfg, raw=False)
    elif bev == "standard":
        bev_view = _standard_bev(pts, cfg)
    else:
        raise ValueError(f"unknown BEV kind {bev!r}; choose 'ndt' or 'standard'")
    return _range_image(pts, cfg), bev_view


def _check_points(xyz: np.ndarray, intensity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.asarray(xyz)
    intensity = np.asarray(intensity)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got {xyz.shape}")
    if intensity.shape != (xyz.shape[0],):
        raise ValueError(f"intensity must be ({xyz.shape[0]},), got {intensity.shape}")
    return xyz, intensity
