"""The cars of a procedural town: parked cars per session (which spots are taken, by what)
and moving traffic along the streets, with their meshes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mptf_ros.world.materials import PAINTS, Mat
from mptf_ros.world.mesh import _BOX_FACES, MeshBuilder, box

#: a :class:`mptf_ros.world.town.Town` (which imports this module)
Town = Any

__all__ = ["CarState", "car_states", "traffic_cars", "traffic_mesh", "add_car"]

CarState = tuple[float, float, float, float, float, float, int, int]


def car_states(seed: int, spots: np.ndarray, session: int) -> list[CarState | None]:
    """Per spot: the parked car of this session (x, y, yaw, length, width, height, paint, van) or None.

    Session 0 draws from (seed, spot); a later session keeps that car with probability 0.55 and
    otherwise draws again (the car moved, left, or a new one arrived), so changes are
    independent per spot and never shift other objects.
    """
    out: list[CarState | None] = []
    for i, (x, y, yaw, kind) in enumerate(spots):
        rng = np.random.default_rng([seed, 101, i])
        if session > 0:
            rk = np.random.default_rng([seed, 101, i, session])
            if rk.random() >= 0.55:
                rng = rk
        p_occ = 0.88 if kind == 0 else 0.7
        if rng.random() >= p_occ:
            out.append(None)
            continue
        van = int(rng.random() < 0.12)
        length = rng.uniform(5.0, 5.6) if van else rng.uniform(3.9, 4.9)
        width = rng.uniform(1.95, 2.05) if van else rng.uniform(1.7, 1.92)
        height = rng.uniform(2.0, 2.4) if van else rng.uniform(1.4, 1.7)
        shift = rng.uniform(-0.5, 0.5)
        flip = math.pi if rng.random() < (0.5 if kind == 1 else 0.0) else 0.0
        paint = int(PAINTS[int(rng.integers(len(PAINTS)))])
        cx = x + shift * math.cos(yaw)
        cy = y + shift * math.sin(yaw)
        out.append((round(cx, 4), round(cy, 4), yaw + flip, length, width, height, paint, van))
    return out


def traffic_cars(town: Town, session: int) -> np.ndarray:
    """(K, 13): axis (0 x-road), coord, direction (+-1), lane offset, s0, speed, lo, length,
    car length, width, height, paint, van; about one car per 32 m of lane."""
    rng = np.random.default_rng([town.seed, 909, session])
    x0, x1, y0, y1 = town.extent
    rows = []
    for axis, roads, lo, hi in ((0, town.x_roads, y0 - 20, y1 + 20), (1, town.y_roads, x0 - 20, x1 + 20)):
        for road in roads:
            for direction in (1.0, -1.0):
                for lane in range(road.lanes):
                    off = (road.lanes - 0.5 - lane) * road.lane_width
                    for _ in range(int(rng.poisson((hi - lo) / 32.0))):
                        van = rng.random() < 0.12
                        rows.append([
                            axis, road.coord, direction, off + rng.uniform(-0.25, 0.25), rng.uniform(0, hi - lo),
                            rng.uniform(6.0, 11.0), lo, hi - lo,
                            rng.uniform(5.0, 5.6) if van else rng.uniform(3.9, 4.9),
                            rng.uniform(1.95, 2.05) if van else rng.uniform(1.7, 1.92),
                            rng.uniform(2.0, 2.4) if van else rng.uniform(1.4, 1.7),
                            int(PAINTS[int(rng.integers(len(PAINTS)))]), int(van),
                        ])
    return np.array(rows, dtype=np.float64).reshape(-1, 13)


_UNIT_BOX = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0],
                      [-0.5, -0.5, 1], [0.5, -0.5, 1], [0.5, 0.5, 1], [-0.5, 0.5, 1]], dtype=np.float64)


def traffic_mesh(cars: np.ndarray, x: np.ndarray, y: np.ndarray, height_fn: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moving cars as two boxes each (body, glass cabin; vans one box), built vectorised:
    triangles, material and car index per triangle."""
    k = len(cars)
    axis, direction = cars[:, 0], cars[:, 2]
    ln, w, hgt, paint, van = (cars[:, 8 + j] for j in range(5))
    yaw = np.where(axis == 0, np.pi / 2, 0.0) + np.where(direction > 0, 0.0, np.pi)
    z0 = height_fn(x, y)
    # (k, 2, 4): centre offset along, size along, size across, z bottom, z top per box
    body_top = np.where(van > 0, hgt, 0.95)
    boxes = np.stack([
        np.stack([np.zeros(k), ln, w, np.full(k, 0.3), body_top], 1),
        np.stack([-0.08 * ln, 0.5 * ln, w - 0.14, np.full(k, 0.95), np.where(van > 0, 0.96, hgt)], 1),
    ], 1)
    u = _UNIT_BOX[None, None]
    lx = boxes[..., 0, None] + u[..., 0] * boxes[..., 1, None]
    ly = u[..., 1] * boxes[..., 2, None]
    lz = boxes[..., 3, None] + u[..., 2] * (boxes[..., 4, None] - boxes[..., 3, None])
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    verts = np.stack([x[:, None, None] + c * lx - s * ly, y[:, None, None] + s * lx + c * ly,
                      z0[:, None, None] + lz], -1).reshape(-1, 3)
    faces = (_BOX_FACES[None] + 8 * np.arange(2 * k)[:, None, None]).reshape(-1, 3)
    mat = np.stack([paint, np.full(k, float(Mat.CAR_GLASS))], 1)
    mat = np.repeat(mat.reshape(-1), 12).astype(np.int16)
    obj = np.repeat(np.arange(k, dtype=np.int32), 24)
    return verts[faces].astype(np.float32), mat, obj


def add_car(mb: MeshBuilder, state: CarState, height_fn: Any, obj: int) -> None:
    x, y, yaw, length, width, height, paint, van = state
    z0 = float(height_fn(x, y))
    c, s = math.cos(yaw), math.sin(yaw)

    def at(dx: float, dy: float) -> tuple[float, float]:
        return x + c * dx - s * dy, y + s * dx + c * dy

    for sx in (-1, 1):
        for sy in (-1, 1):
            wx, wy = at(sx * (0.5 * length - 0.75), sy * (0.5 * width - 0.12))
            mb.add(box((wx, wy, z0 + 0.32), (0.64, 0.22, 0.64), yaw), Mat.TYRE, obj)
    if van:
        mb.add(box((x, y, z0 + 0.35 + 0.5 * (height - 0.35)), (length, width, height - 0.35), yaw), paint, obj)
        return
    belt = z0 + 0.95
    mb.add(box((x, y, 0.5 * (z0 + 0.3 + belt)), (length, width, belt - z0 - 0.3), yaw), paint, obj)
    cab_len = 0.5 * length
    cx, cy = at(-0.08 * length, 0.0)
    top = z0 + height
    mb.add(box((cx, cy, 0.5 * (belt + top - 0.06)), (cab_len, width - 0.14, top - 0.06 - belt), yaw), Mat.CAR_GLASS, obj)
    mb.add(box((cx, cy, top - 0.03), (cab_len - 0.2, width - 0.2, 0.06), yaw), paint, obj)
