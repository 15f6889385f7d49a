"""What stands on the lots of a procedural town's blocks: buildings of varied footprint (boxes,
L-shapes, upper setbacks, balconies, cornices, rooftop units, front yards), small parks and
parking lots, placed by the town generator's random streams."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mptf_ros.world.materials import Kind, Mat
from mptf_ros.world.mesh import box, ellipsoid
from mptf_ros.world.town_furniture import fence, tree
from mptf_ros.world.town_parts import CURB_HEIGHT

#: the town generator (``mptf_ros.world.town._Generator``, which imports this module)
_Generator = Any

__all__ = ["fill_lots"]


def fill_lots(g: _Generator, x0: float, x1: float, y0: float, y1: float, south: bool, north: bool) -> None:
    """Cut a block's inner area into lots along x and fill each with a park, a parking lot or a
    building; rows face the street on the ``south``/``north`` side where there is one."""
    r = g.rngs["lots"]
    depth = y1 - y0
    if depth < 6 or x1 - x0 < 6:
        return
    rows = []
    if south and north and depth > 20:
        mid = y0 + depth * r.uniform(0.42, 0.58)
        rows = [(y0, mid, 1), (mid, y1, -1)]
    elif north and not south:
        rows = [(y0, y1, -1)]
    else:
        rows = [(y0, y1, 1)]
    for ra, rb, facing in rows:
        xa = x0
        while xa < x1 - 1:
            w = r.uniform(8.0, 22.0)
            xb = x1 if x1 - (xa + w) < 8.0 else xa + w
            u = r.random()
            if u < 0.15:
                _park(g, xa, xb, ra, rb, facing)
            elif u < 0.23:
                _parking_lot(g, xa, xb, ra, rb, facing)
            else:
                _building(g, xa, xb, ra, rb, facing)
            xa = xb


def _building(g: _Generator, x0: float, x1: float, y0: float, y1: float, facing: int) -> None:
    r = g.rngs["buildings"]
    setback = 0.0 if r.random() < 0.65 else r.uniform(0.5, 4.0)
    gl = 0.0 if r.random() < 0.7 else r.uniform(1.0, 3.0)
    gr = 0.0 if r.random() < 0.7 else r.uniform(1.0, 3.0)
    bx0, bx1 = x0 + gl, x1 - gr
    if bx1 - bx0 < 5:
        bx0, bx1 = x0, x1
    avail = (y1 - y0) - setback
    if avail < 5:
        setback, avail = 0.0, y1 - y0
    depth = min(avail, r.uniform(8.0, 18.0))
    front = y0 + setback if facing == 1 else y1 - setback
    fy0, fy1 = (front, front + depth) if facing == 1 else (front - depth, front)
    floors = int(r.choice([1, 2, 2, 3, 3, 4, 4, 5, 6, 8, 10]))
    fh = r.uniform(2.9, 3.6)
    corners_x = np.array([bx0, bx1, bx1, bx0])
    corners_y = np.array([fy0, fy0, fy1, fy1])
    zg = g.h(corners_x, corners_y) + CURB_HEIGHT
    base, top = float(zg.min()) - 0.3, float(zg.max()) + floors * fh
    glassy = r.random() < 0.15
    facade = Mat.CONCRETE if glassy else int(r.choice([Mat.CONCRETE, Mat.BRICK, Mat.PLASTER]))
    bay = r.uniform(2.4, 4.0)
    wh, wv = (0.85, 0.8) if glassy else (r.uniform(0.35, 0.7), r.uniform(0.4, 0.65))
    obj = g.new_object(Kind.BUILDING, (float(zg.min()), fh, bay, wh, wv))
    add = g.static.add

    def block(xa: float, xb: float, ya: float, yb: float, za: float, zb: float, mat: int = facade) -> None:
        add(box((0.5 * (xa + xb), 0.5 * (ya + yb), 0.5 * (za + zb)), (xb - xa, yb - ya, zb - za)), mat, obj)

    if r.random() < 0.3 and depth > 10:
        d1 = depth * r.uniform(0.45, 0.7)
        wf = r.uniform(0.4, 0.7) * (bx1 - bx0)
        left = r.random() < 0.5
        wx0, wx1 = (bx0, bx0 + wf) if left else (bx1 - wf, bx1)
        if facing == 1:
            block(bx0, bx1, fy0, fy0 + d1, base, top)
            block(wx0, wx1, fy0 + d1 - 0.1, fy1, base, top - fh * r.integers(0, 2))
        else:
            block(bx0, bx1, fy1 - d1, fy1, base, top)
            block(wx0, wx1, fy0, fy1 - d1 + 0.1, base, top - fh * r.integers(0, 2))
    else:
        block(bx0, bx1, fy0, fy1, base, top)
    if floors >= 4 and r.random() < 0.25:
        inset = r.uniform(2.0, 4.0)
        extra = fh * r.integers(1, 3)
        iy0, iy1 = (fy0 + inset, fy1) if facing == 1 else (fy0, fy1 - inset)
        if iy1 - iy0 > 3:
            block(bx0 + 1.0, bx1 - 1.0, iy0, iy1, top - 0.1, top + extra)
    if r.random() < 0.5:
        block(bx0 - 0.3, bx1 + 0.3, fy0 - 0.3, fy1 + 0.3, top - 0.45, top - 0.05, Mat.CONCRETE)
    if r.random() < 0.4:
        sx, sy = r.uniform(1.5, 3.0), r.uniform(1.5, 3.0)
        cx = r.uniform(bx0 + sx, max(bx1 - sx, bx0 + sx + 0.1))
        cy = r.uniform(fy0 + sy, max(fy1 - sy, fy0 + sy + 0.1))
        block(cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2, top - 0.1, top + r.uniform(1.0, 2.2), Mat.METAL)
    if setback > 1.5:  # front yard: bushes and now and then a tree
        ry = (y0, fy0) if facing == 1 else (fy1, y1)
        rv = g.rngs["trees"]
        for _ in range(int(rv.integers(0, 4))):
            bx, by = rv.uniform(bx0, bx1), rv.uniform(ry[0] + 0.5, max(ry[1] - 0.5, ry[0] + 0.6))
            rad = rv.uniform(0.5, min(1.3, 0.5 * setback + 0.3))
            bz = float(g.h(bx, by)) + CURB_HEIGHT
            veg = g.new_object(Kind.VEGETATION)
            g.static.add(ellipsoid((bx, by, bz + rad * 0.7), (rad, rad, rad * rv.uniform(0.7, 1.1)), rv, 0.2, 1),
                            Mat.FOLIAGE, veg)
        if rv.random() < 0.3:
            tree(g, rv.uniform(bx0 + 1, max(bx1 - 1, bx0 + 1.1)), 0.5 * (ry[0] + ry[1]), rv)
    add(box((0.5 * (bx0 + bx1), 0.5 * (fy0 + fy1), top - 0.02), (bx1 - bx0 - 0.2, fy1 - fy0 - 0.2, 0.06)), Mat.ROOF, obj)
    if floors >= 2 and r.random() < 0.35:
        out = r.uniform(0.9, 1.4)
        frac = r.uniform(0.5, 0.9)
        cx, half = 0.5 * (bx0 + bx1), 0.5 * frac * (bx1 - bx0)
        fy = fy0 if facing == 1 else fy1
        for k in range(1, floors):
            z = float(zg.min()) + k * fh
            ya, yb = (fy - out, fy) if facing == 1 else (fy, fy + out)
            block(cx - half, cx + half, ya, yb, z - 0.18, z, Mat.CONCRETE)
            ye = ya if facing == 1 else yb - 0.05
            block(cx - half, cx + half, ye, ye + 0.05, z, z + 1.0, Mat.METAL)


def _park(g: _Generator, x0: float, x1: float, y0: float, y1: float, facing: int) -> None:
    g.paint(x0, x1, y0, y1, Mat.GRASS)
    r = g.rngs["trees"]
    for _ in range(int(r.integers(1, 5))):
        tree(g, r.uniform(x0 + 2, max(x1 - 2, x0 + 2.1)), r.uniform(y0 + 2, max(y1 - 2, y0 + 2.1)), r)
    if r.random() < 0.5:
        fy = y0 + 0.2 if facing == 1 else y1 - 0.2
        fence(g, x0 + 0.3, fy, x1 - 0.3, fy)


def _parking_lot(g: _Generator, x0: float, x1: float, y0: float, y1: float, facing: int) -> None:
    g.paint(x0, x1, y0, y1, Mat.ASPHALT)
    n = int((x1 - x0 - 1.0) / 2.6)
    for k in range(n):
        x = x0 + 1.3 + (k + 0.5) * (x1 - x0 - 1.0) / max(n, 1)
        for y in (y0 + 3.0, y1 - 3.0) if y1 - y0 > 11 else (0.5 * (y0 + y1),):
            g.spots.append((x, y, math.pi / 2, 1))
            g.paint(x - 1.3, x - 1.2, y - 2.4, y + 2.4, Mat.MARKING)
