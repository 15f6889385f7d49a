"""Azimuth signatures: one byte per column of a scan, and the yaw between two scans from them.

Small enough to live in the descriptor database beside every vector (``azimuth_signature``),
and compared with an FFT cross-correlation (``yaw_from_signatures``): the signature yaw is
the first guess of every registration and the yaw of a candidate without one.
"""

from __future__ import annotations

import math

import numpy as np

from mptf_ros.descriptors.projection import _columns
from mptf_ros.poses import wrap_angle
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["azimuth_signature", "yaw_from_signatures"]


def azimuth_signature(
    xyz: np.ndarray, cfg: SensorConfig, width: int | None = None, statistic: str = "mean"
) -> np.ndarray:
    """One byte per azimuth column: the column's mean (or max) horizontal range, ``(W,) uint8``.

    The compact view the yaw between two scans is found from (``verification``): columns as
    both network views (``W = width``, default ``cfg.width``); points outside
    ``[min_range, max_range)`` are ignored; an empty column is 0. The range is quantised
    linearly, 255 = ``cfg.max_range``.
    """
    pts = np.asarray(xyz)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"xyz must be an (N, 3) array of points, got shape {pts.shape}")
    w = cfg.width if width is None else int(width)
    if w <= 0:
        raise ValueError(f"signature width must be positive, got {w}")
    if statistic not in ("mean", "max"):
        raise ValueError(f"statistic must be 'mean' or 'max', got {statistic!r}")
    # float32 is ample for one byte per column, and numpy's float32 maths is vectorised.
    x, y, z = (np.ascontiguousarray(pts[:, i], dtype=np.float32) for i in range(3))
    rho2 = x * x
    rho2 += y * y
    r2 = z * z
    r2 += rho2
    with np.errstate(invalid="ignore"):
        keep = (r2 >= np.float32(cfg.min_range) ** 2) & (rho2 < np.float32(cfg.max_range) ** 2)
    keep = np.flatnonzero(keep)  # NaN coordinates fail both comparisons
    rho = np.sqrt(rho2[keep]).astype(np.float64)
    u = _columns(x[keep], y[keep], w).astype(np.intp)
    if statistic == "mean":
        count = np.bincount(u, minlength=w)
        sig = np.bincount(u, weights=rho, minlength=w) / np.maximum(count, 1)
    else:
        sig = np.zeros(w)
        np.maximum.at(sig, u, rho)
    return np.clip(np.rint(sig * (255.0 / cfg.max_range)), 0, 255).astype(np.uint8)


def yaw_from_signatures(sig_query: np.ndarray, sig_match: np.ndarray) -> float:
    """Yaw (rad, in [-pi, pi)) taking the query scan onto the match scan, from two signatures.

    The signatures are centred and circularly cross-correlated with an FFT; the best shift k
    satisfies ``sig_match[u] ~= sig_query[u + k]``, i.e. the match is the query rotated by
    ``+k * 2pi / W``. The peak is refined by a parabola through its neighbours.
    """
    q = np.asarray(sig_query, dtype=np.float64)
    m = np.asarray(sig_match, dtype=np.float64)
    if q.ndim != 1 or q.shape != m.shape or q.size < 3:
        raise ValueError(f"signatures must be 1-D of the same length >= 3, got {q.shape} and {m.shape}")
    w = q.size
    q = q - q.mean()
    m = m - m.mean()
    corr = np.fft.irfft(np.conj(np.fft.rfft(m)) * np.fft.rfft(q), n=w)
    k = int(np.argmax(corr))
    left, mid, right = corr[(k - 1) % w], corr[k], corr[(k + 1) % w]
    denom = left - 2.0 * mid + right
    delta = 0.5 * (left - right) / denom if denom < 0 else 0.0
    return wrap_angle((k + delta) * 2.0 * math.pi / w)
