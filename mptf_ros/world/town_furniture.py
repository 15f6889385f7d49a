"""Street furniture of a procedural town: street lights, avenue trees, signs, parking spots,
fences and hedges along every street, placed by the town generator's random streams."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mptf_ros.world.materials import Kind, Mat
from mptf_ros.world.mesh import MeshBuilder, box, ellipsoid, prism
from mptf_ros.world.town_parts import CURB_HEIGHT, Road, _Part, _Removable

#: the town generator (``mptf_ros.world.town._Generator``, which imports this module)
_Generator = Any

__all__ = ["furnish_streets", "tree", "fence"]


def furnish_streets(g: _Generator) -> None:
    """Furnish both sides of every street piece of the generator ``g``'s town, x roads first."""
    ext = g.extent
    for road in g.x_roads:
        _furnish(g, road, g.bounds(g.y_roads, ext[2], ext[3]))
    for road in g.y_roads:
        _furnish(g, road, g.bounds(g.x_roads, ext[0], ext[1]))


def _furnish(g: _Generator, road: Road, pieces: list[tuple[float, float, Road | None, Road | None]]) -> None:
    """Lights, trees, signs, parking spots and fences along both sides of each street piece."""
    rf, rt, rs = g.rngs["furniture"], g.rngs["trees"], g.rngs["signs"]
    for s0, s1, before, after in pieces:
        # keep clear of the crossing sidewalks
        a0 = s0 + (before.sidewalk if before else 0.0) + 1.0
        a1 = s1 - (after.sidewalk if after else 0.0) - 1.0
        if a1 - a0 < 6:
            continue
        for side in (-1, 1):
            curb = road.coord + side * road.half_carriage

            def at(across: float, along: float) -> tuple[float, float]:
                return (curb + side * across, along) if road.axis == "x" else (along, curb + side * across)

            heading_along = (math.pi / 2) if road.axis == "x" else 0.0
            # street lights
            lights: list[float] = []
            if rf.random() < 0.85:
                pos = a0 + rf.uniform(2, 10)
                while pos < a1 - 2:
                    lights.append(pos)
                    x, y = at(0.5, pos)
                    _light(g, x, y, road, side)
                    pos += rf.uniform(24, 34)
            # avenue trees
            if rt.random() < 0.85:
                pos = a0 + rt.uniform(2, 6)
                while pos < a1 - 2:
                    if all(abs(pos - q) > 3 for q in lights):
                        x, y = at(1.3, pos)
                        tree(g, x, y, rt)
                    pos += rt.uniform(5, 9)
            # signs near the ends (facing approaching traffic) and mid-block
            for end_pos, p in ((a1 - 1.0, 0.6), (a0 + 1.0, 0.6), (0.5 * (a0 + a1), 0.25)):
                if rs.random() < p:
                    x, y = at(0.35, end_pos)
                    _sign(g, x, y, road.axis, rs)
            # parking
            if road.parking:
                pos = a0 + 5.0
                while pos < a1 - 5.5:
                    x, y = at(-1.1, pos)
                    g.spots.append((x, y, heading_along, 0))
                    pos += rf.uniform(5.6, 6.6)
            # fences at the back of the sidewalk
            if rf.random() < 0.2:
                fa = rf.uniform(a0, 0.5 * (a0 + a1))
                fb = min(fa + rf.uniform(8, 25), a1)
                xa, ya = at(road.sidewalk - 0.15, fa)
                xb, yb = at(road.sidewalk - 0.15, fb)
                fence(g, xa, ya, xb, yb)
            # hedges at the back of the sidewalk
            if rf.random() < 0.25:
                fa = rf.uniform(a0, 0.5 * (a0 + a1))
                fb = min(fa + rf.uniform(6, 30), a1)
                depth = rf.uniform(0.6, 1.1)
                xa, ya = at(road.sidewalk - depth / 2, fa)
                xb, yb = at(road.sidewalk - depth / 2, fb)
                _hedge(g, xa, ya, xb, yb, depth, rf.uniform(0.9, 1.9))


def _light(g: _Generator, x: float, y: float, road: Road, side: int) -> None:
    r = g.rngs["furniture"]
    z = float(g.h(x, y)) + CURB_HEIGHT
    hgt = r.uniform(6.5, 9.0)
    obj = g.new_object(Kind.POLE)
    g.static.add(prism((x, y, z - 0.1), 0.11, hgt + 0.1, 8), Mat.METAL, obj)
    arm = 1.8
    if road.axis == "x":
        cx, cy, size = x - side * arm / 2, y, (arm, 0.1, 0.1)
        hx, hy = x - side * arm, y
    else:
        cx, cy, size = x, y - side * arm / 2, (0.1, arm, 0.1)
        hx, hy = x, y - side * arm
    g.static.add(box((cx, cy, z + hgt - 0.1), size), Mat.METAL, obj)
    g.static.add(box((hx, hy, z + hgt - 0.25), (0.6, 0.6, 0.18)), Mat.METAL, obj)


def tree(g: _Generator, x: float, y: float, r: np.random.Generator) -> None:
    """A tree (trunk and porous crown) at (x, y) drawn from ``r``; removable in later sessions."""
    z = float(g.h(x, y)) + CURB_HEIGHT
    trunk_h = r.uniform(1.8, 3.5)
    rad = r.uniform(0.12, 0.3)
    crown_r = r.uniform(1.6, 3.6)
    crown_z = r.uniform(1.2, 3.0)
    obj = g.new_object(Kind.TREE)
    mb = MeshBuilder()
    mb.add(prism((x, y, z - 0.1), rad, trunk_h + crown_z * 0.6, 7), Mat.BARK, obj)
    mb.add(ellipsoid((x, y, z + trunk_h + crown_z * 0.8), (crown_r, crown_r * r.uniform(0.8, 1.2), crown_z), r, 0.18, 2),
           Mat.FOLIAGE, obj)
    t, _, m, o = mb.build()
    removed = int(np.random.default_rng([g.seed, 202, obj]).geometric(0.12))
    g.trees.append(_Removable(_Part(t, m, o), removed))


def _sign(g: _Generator, x: float, y: float, axis: str, r: np.random.Generator) -> None:
    z = float(g.h(x, y)) + CURB_HEIGHT
    hgt = r.uniform(2.1, 2.8)
    w, hh = (0.7, 0.7) if r.random() < 0.6 else (r.uniform(0.8, 1.2), r.uniform(0.5, 0.8))
    obj = g.new_object(Kind.SIGN)
    mb = MeshBuilder()
    mb.add(prism((x, y, z - 0.1), 0.035, hgt + 0.1, 6), Mat.METAL, obj)
    size = (w, 0.03, hh) if axis == "x" else (0.03, w, hh)
    mb.add(box((x, y, z + hgt + hh / 2 - 0.1), size), Mat.SIGN, obj)
    t, _, m, o = mb.build()
    removed = int(np.random.default_rng([g.seed, 303, obj]).geometric(0.15))
    g.signs.append(_Removable(_Part(t, m, o), removed))


def _hedge(g: _Generator, xa: float, ya: float, xb: float, yb: float, depth: float, hgt: float) -> None:
    cx, cy = 0.5 * (xa + xb), 0.5 * (ya + yb)
    length = math.hypot(xb - xa, yb - ya)
    if length < 2:
        return
    obj = g.new_object(Kind.VEGETATION)
    z = float(g.h(cx, cy)) + CURB_HEIGHT
    g.static.add(box((cx, cy, z + hgt / 2 - 0.05), (length, depth, hgt), math.atan2(yb - ya, xb - xa)), Mat.FOLIAGE, obj)


def fence(g: _Generator, xa: float, ya: float, xb: float, yb: float) -> None:
    """A fence from (xa, ya) to (xb, yb): posts and either solid panels or two rails."""
    r = g.rngs["fences"]
    length = math.hypot(xb - xa, yb - ya)
    if length < 2:
        return
    obj = g.new_object(Kind.FENCE)
    yaw = math.atan2(yb - ya, xb - xa)
    hgt = r.uniform(0.9, 1.6)
    n = int(length / 2.4) + 1
    for k in range(n + 1):
        t = k / n
        x, y = xa + (xb - xa) * t, ya + (yb - ya) * t
        g.static.add(prism((x, y, float(g.h(x, y)) + CURB_HEIGHT - 0.1), 0.04, hgt + 0.1, 4), Mat.METAL, obj)
    cx, cy = 0.5 * (xa + xb), 0.5 * (ya + yb)
    zc = float(g.h(cx, cy)) + CURB_HEIGHT
    if r.random() < 0.5:  # solid panels
        g.static.add(box((cx, cy, zc + 0.5 * hgt), (length, 0.04, hgt - 0.1), yaw), Mat.FENCE, obj)
    else:  # two rails
        for zr in (0.35 * hgt, 0.9 * hgt):
            g.static.add(box((cx, cy, zc + zr), (length, 0.05, 0.06), yaw), Mat.FENCE, obj)
