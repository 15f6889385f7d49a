"""Loop candidate message layout: encode/decode with plain objects and real std_msgs."""

from __future__ import annotations

import math
from dataclasses import fields
from types import SimpleNamespace

import numpy as np
import pytest

from mptf_ros.loop_candidates import FIELDS, LABEL, LoopCandidate, decode, encode, from_rows, to_rows

SPEC_LABEL = "query_stamp,match_stamp,query_id,match_id,distance,yaw,x,y,z,qx,qy,qz,qw,fitness"


def sample(rng: np.random.Generator, k: int) -> list[LoopCandidate]:
    out = []
    for i in range(k):
        c = LoopCandidate(query_stamp=1700000000.25 + i, match_stamp=1699999000.5, query_id=1000 + i, match_id=7 * i,
                          distance=0.1 * (i + 1), yaw=float(rng.uniform(-math.pi, math.pi)))
        if i % 2 == 0:
            a = rng.uniform(-math.pi, math.pi)
            t = np.eye(4)
            t[:3, :3] = [[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]]
            t[:3, 3] = rng.uniform(-5, 5, 3)
            c = c.with_transform(t)
            c.fitness = 0.8
        out.append(c)
    return out


def same(a: list[LoopCandidate], b: list[LoopCandidate]) -> bool:
    return np.array_equal(to_rows(a), to_rows(b), equal_nan=True)


def test_fields_are_the_spec_labels() -> None:
    assert LABEL == SPEC_LABEL and len(FIELDS) == 14
    assert tuple(f.name for f in fields(LoopCandidate)) == FIELDS
    c = LoopCandidate()
    assert all(math.isnan(getattr(c, f)) for f in FIELDS) and not c.has_pose and c.transform() is None


def test_rows_follow_field_order(rng: np.random.Generator) -> None:
    cands = sample(rng, 3)
    rows = to_rows(cands)
    assert rows.shape == (3, 14) and rows.dtype == np.float64
    for c, r in zip(cands, rows):
        for j, name in enumerate(FIELDS):
            v = getattr(c, name)
            assert (math.isnan(v) and math.isnan(r[j])) or r[j] == v
    assert to_rows([]).shape == (0, 14)
    assert same(from_rows(rows), cands)


def test_transform_round_trip(rng: np.random.Generator) -> None:
    for c in sample(rng, 4)[::2]:
        t = c.transform()
        assert t is not None and c.has_pose and c.qw >= 0
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(to_rows([c.with_transform(t)]), to_rows([c]), atol=1e-12)
    a = 3.0  # near pi: the non-trace branch of the quaternion conversion
    r = np.array([[1, 0, 0, 0], [0, math.cos(a), -math.sin(a), 0], [0, math.sin(a), math.cos(a), 0], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(LoopCandidate().with_transform(r).transform(), r, atol=1e-12)


def test_plain_objects_round_trip(rng: np.random.Generator) -> None:
    cands = sample(rng, 5)
    msg = encode(cands)
    d0, d1 = msg.layout.dim
    assert (d0.label, d0.size, d0.stride) == ("candidates", 5, 70)
    assert (d1.label, d1.size, d1.stride) == (SPEC_LABEL, 14, 14)
    assert len(msg.data) == 70 and msg.data[14] == cands[1].query_stamp
    assert same(decode(msg), cands)
    empty = encode([])
    assert empty.layout.dim[0].size == 0 and decode(empty) == []


def test_real_float64multiarray_round_trip(rng: np.random.Generator) -> None:
    msgs = pytest.importorskip("std_msgs.msg")
    cands = sample(rng, 4)
    msg = encode(cands, msgs.Float64MultiArray(), msgs.MultiArrayDimension)
    assert isinstance(msg, msgs.Float64MultiArray)
    assert all(isinstance(d, msgs.MultiArrayDimension) for d in msg.layout.dim)
    assert same(decode(msg), cands)
    # A message built by hand the way another node would, with NaN where not estimated.
    other = msgs.Float64MultiArray()
    other.layout.dim = [msgs.MultiArrayDimension(label="candidates", size=1, stride=14),
                        msgs.MultiArrayDimension(label=SPEC_LABEL, size=14, stride=14)]
    other.data = [10.0, 2.0, 5.0, 1.0, 0.3, 0.1] + [math.nan] * 7 + [0.9]
    (c,) = decode(other)
    assert (c.query_stamp, c.match_stamp, c.query_id, c.match_id, c.distance, c.yaw, c.fitness) == (10, 2, 5, 1, 0.3, 0.1, 0.9)
    assert math.isnan(c.x) and not c.has_pose


@pytest.mark.parametrize(
    "dims,n",
    [
        ([], 14),
        ([("candidates", 1, 14)], 14),
        ([("candidates", 1, 14), ("x,y", 14, 14)], 14),
        ([("rows", 1, 14), (SPEC_LABEL, 14, 14)], 14),
        ([("candidates", 2, 28), (SPEC_LABEL, 14, 14)], 14),
        ([("candidates", 1, 14), (SPEC_LABEL, 13, 13)], 13),
        ([("candidates", 1, 15), (SPEC_LABEL, 14, 14)], 14),
        ([("candidates", 1, 14), (SPEC_LABEL, 14, 14)], 15),
    ],
)
def test_malformed_layouts_are_refused(dims: list[tuple[str, int, int]], n: int) -> None:
    msg = SimpleNamespace(
        layout=SimpleNamespace(dim=[SimpleNamespace(label=a, size=b, stride=c) for a, b, c in dims], data_offset=0),
        data=[0.0] * n,
    )
    with pytest.raises(ValueError):
        decode(msg)
    with pytest.raises(ValueError):
        decode(SimpleNamespace(data=[]))


