"""Loop candidates and their ``std_msgs/Float64MultiArray`` layout on ``/mptf/loop_candidates``.

One message per keyframe: ``layout.dim[0]`` = (``candidates``, k, 14k), ``layout.dim[1]`` =
(the 14 labels joined by commas, 14, 14), ``data`` row major, one row per candidate, best
first. This module has no ROS import: ``encode`` fills any object shaped like the message (the
ROS layer passes the real message and ``MultiArrayDimension``), ``decode`` reads only
``msg.layout`` and ``msg.data``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import astuple, dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from mptf_ros.poses import pose_from_xyzquat, quat_from_matrix

__all__ = ["FIELDS", "LABEL", "ROWS_LABEL", "LoopCandidate", "to_rows", "from_rows", "encode", "decode"]

#: The 14 columns of a candidate row, in order (contract).
FIELDS: tuple[str, ...] = (
    "query_stamp",
    "match_stamp",
    "query_id",
    "match_id",
    "distance",
    "yaw",
    "x",
    "y",
    "z",
    "qx",
    "qy",
    "qz",
    "qw",
    "fitness",
)
#: Label of ``layout.dim[1]``.
LABEL = ",".join(FIELDS)
#: Label of ``layout.dim[0]``.
ROWS_LABEL = "candidates"
_NAN = math.nan


@dataclass
class LoopCandidate:
    """One loop candidate: query and match keyframes, descriptor distance, yaw and T_match_query.

    Stamps in seconds, ids are keyframe ids, ``yaw`` (rad) takes the query scan onto the match
    scan, (x..qw) is the relative pose mapping query points into the match frame, ``fitness`` in
    [0, 1] is the registration inlier share. NaN where not estimated.
    """

    query_stamp: float = _NAN
    match_stamp: float = _NAN
    query_id: float = _NAN
    match_id: float = _NAN
    distance: float = _NAN
    yaw: float = _NAN
    x: float = _NAN
    y: float = _NAN
    z: float = _NAN
    qx: float = _NAN
    qy: float = _NAN
    qz: float = _NAN
    qw: float = _NAN
    fitness: float = _NAN

    @property
    def has_pose(self) -> bool:
        """True when the relative pose (x..qw) was estimated."""
        return all(math.isfinite(v) for v in (self.x, self.y, self.z, self.qx, self.qy, self.qz, self.qw))

    def transform(self) -> np.ndarray | None:
        """T_match_query as a 4x4 matrix, None when the pose was not estimated."""
        if not self.has_pose:
            return None
        try:
            return pose_from_xyzquat(self.x, self.y, self.z, self.qx, self.qy, self.qz, self.qw)
        except ValueError:  # a quaternion without a direction
            return None

    def with_transform(self, t: np.ndarray) -> LoopCandidate:
        """A copy with (x..qw) set from a 4x4 rigid transform T_match_query."""
        t = np.asarray(t, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"transform must be 4x4, got {t.shape}")
        qx, qy, qz, qw = quat_from_matrix(t[:3, :3])
        values = dict(zip(FIELDS, astuple(self)))
        values.update(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3]), qx=qx, qy=qy, qz=qz, qw=qw)
        return LoopCandidate(**values)


def to_rows(cands: Iterable[LoopCandidate]) -> np.ndarray:
    """Candidates as a (k, 14) float64 array in FIELDS order."""
    rows = [astuple(c) for c in cands]
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), len(FIELDS))


def from_rows(rows: np.ndarray) -> list[LoopCandidate]:
    """The inverse of ``to_rows``."""
    a = np.asarray(rows, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != len(FIELDS):
        raise ValueError(f"candidate rows must have shape (k, {len(FIELDS)}), got {a.shape}")
    return [LoopCandidate(*map(float, r)) for r in a]


def encode(
    cands: Sequence[LoopCandidate],
    msg: Any = None,
    dim_factory: Callable[[], Any] | None = None,
) -> Any:
    """Fill ``msg`` (a Float64MultiArray or look-alike; a plain object when None) and return it.

    ``dim_factory`` makes one ``MultiArrayDimension``; without it plain objects with ``label``,
    ``size`` and ``stride`` are used.
    """
    rows = to_rows(cands)
    k = len(rows)
    if msg is None:
        msg = SimpleNamespace(layout=SimpleNamespace(dim=[], data_offset=0), data=[])
    make = dim_factory or (lambda: SimpleNamespace(label="", size=0, stride=0))
    dims = []
    for label, size, stride in ((ROWS_LABEL, k, len(FIELDS) * k), (LABEL, len(FIELDS), len(FIELDS))):
        d = make()
        d.label, d.size, d.stride = label, size, stride
        dims.append(d)
    msg.layout.dim = dims
    if hasattr(msg.layout, "data_offset"):
        msg.layout.data_offset = 0
    msg.data = rows.reshape(-1).tolist()
    return msg


def decode(msg: Any) -> list[LoopCandidate]:
    """Candidates of a ``/mptf/loop_candidates`` message, best first; ValueError when malformed."""
    try:
        dims = list(msg.layout.dim)
        data = np.asarray(msg.data, dtype=np.float64).reshape(-1)
    except (AttributeError, TypeError, ValueError) as err:
        raise ValueError(f"not a Float64MultiArray-like message: {err}") from err
    if len(dims) != 2:
        raise ValueError(f"loop candidate layout needs 2 dims (candidates, fields), got {len(dims)}")
    d0, d1 = dims
    offset = int(getattr(msg.layout, "data_offset", 0) or 0)
    if d1.label != LABEL:
        raise ValueError(f"layout.dim[1].label must be {LABEL!r}, got {d1.label!r}")
    if d0.label != ROWS_LABEL:
        raise ValueError(f"layout.dim[0].label must be {ROWS_LABEL!r}, got {d0.label!r}")
    k = int(d0.size)
    nf = len(FIELDS)
    if int(d1.size) != nf or int(d1.stride) != nf or int(d0.stride) != nf * k:
        raise ValueError(
            f"layout sizes/strides must be ({k}, {nf * k}) and ({nf}, {nf}), got "
            f"({d0.size}, {d0.stride}) and ({d1.size}, {d1.stride})"
        )
    if offset < 0 or len(data) != offset + nf * k:
        raise ValueError(f"data has {len(data)} values, layout needs {offset + nf * k}")
    return from_rows(data[offset : offset + nf * k].reshape(k, nf))

