"""A procedural town, deterministic from its seed: roads, blocks, buildings, street furniture.

Layout: a grid of streets (one or two lanes each way, optional parking lanes, sidewalks behind a
15 cm curb) with blocks of varied size between them; blocks are cut into lots holding buildings
of varied footprint (boxes, L-shapes, upper setbacks, balconies, cornices, rooftop units and
windows), small parks and parking lots. Along the streets: street lights, signs, trees (trunk
and porous crown), fences and parked cars. The ground follows a gentle slope with long
undulations; its paint (lane lines, stop lines, crosswalks) lives in a 10 cm material raster.

Sessions (revisits on other days) change only cars (moved, gone, new), trees and signs
(some removed). Everything else, and every random draw, is a pure function of the seed.

Split by what they hold: buildings, parks and parking lots in town_lots.py, street furniture
in town_furniture.py, parked and moving cars in town_cars.py, shared mesh pieces in town_parts.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mptf_ros.world.materials import Kind, Mat
from mptf_ros.world.mesh import MeshBuilder, grid
from mptf_ros.world.town_cars import add_car, car_states, traffic_cars, traffic_mesh
from mptf_ros.world.town_furniture import furnish_streets
from mptf_ros.world.town_lots import fill_lots
from mptf_ros.world.town_parts import CURB_HEIGHT, Road, _Part, _Removable

__all__ = ["Town", "Scene", "Road", "WorldError"]

RASTER_RES = 0.1
MARGIN = 45.0  # metres of town beyond the outer streets


class WorldError(ValueError):
    """Invalid request to the synthetic world (bad seed, unknown sensor, too short drive...)."""


@dataclass
class Scene:
    """Ray-castable triangles of one session, with a material and an object per triangle."""

    triangles: np.ndarray
    material: np.ndarray
    tri_object: np.ndarray
    obj_kind: np.ndarray
    obj_params: np.ndarray
    normals: np.ndarray = field(init=False)
    _embree: Any = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        n = np.cross(e1, e2)
        self.normals = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError as err:  # pragma: no cover - embreex is a hard requirement
            raise WorldError("embreex is required for ray casting: pip install embreex") from err
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, np.ascontiguousarray(self.triangles, dtype=np.float32))

    def __len__(self) -> int:
        return int(len(self.triangles))

    def cast(self, origins: np.ndarray, directions: np.ndarray, max_range: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
        """Distance along each unit direction to the first hit (inf for none) and the triangle hit (-1)."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if o.shape != d.shape or o.ndim != 2 or o.shape[1] != 3:
            raise WorldError(f"origins and directions must both be (N, 3), got {o.shape} and {d.shape}")
        dists = np.full(len(o), max_range, dtype=np.float32)
        res = self._embree.run(o, d, dists=dists, output=1)
        tri = res["primID"].astype(np.int64)
        hit = res["geomID"] >= 0
        tri[~hit] = -1
        t = np.where(hit, res["tfar"], np.inf).astype(np.float32)
        return t, tri


@dataclass
class Town:
    """The town of one seed. Build it with :meth:`Town.generate`; get a session with :meth:`scene`."""

    seed: int
    x_roads: list[Road]
    y_roads: list[Road]
    extent: tuple[float, float, float, float]
    ground_coef: tuple[float, ...]
    raster: np.ndarray
    raster_origin: tuple[float, float]
    static: _Part
    trees: list[_Removable]
    signs: list[_Removable]
    car_spots: np.ndarray  # (S, 4): x, y, yaw, kind (0 street, 1 lot)
    obj_kind: np.ndarray
    obj_params: np.ndarray
    _scenes: dict[int, Scene] = field(default_factory=dict, repr=False)
    _traffic: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    # ----------------------------------------------------------------- queries
    @property
    def xs(self) -> np.ndarray:
        return np.array([r.coord for r in self.x_roads])

    @property
    def ys(self) -> np.ndarray:
        return np.array([r.coord for r in self.y_roads])

    def ground_height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Height of the road surface at (x, y): a gentle slope plus long undulations."""
        gx, gy, a, lx, ly, px, py = self.ground_coef
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return gx * x + gy * y + a * np.sin(x / lx + px) * np.sin(y / ly + py)

    def ground_gradient(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        gx, gy, a, lx, ly, px, py = self.ground_coef
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        dx = gx + a / lx * np.cos(x / lx + px) * np.sin(y / ly + py)
        dy = gy + a / ly * np.sin(x / lx + px) * np.cos(y / ly + py)
        return dx, dy

    def ground_material(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Material code of the ground paint under (x, y) (asphalt, marking, sidewalk, grass...)."""
        x0, y0 = self.raster_origin
        ix = np.clip(((x - x0) / RASTER_RES).astype(np.int64), 0, self.raster.shape[1] - 1)
        iy = np.clip(((y - y0) / RASTER_RES).astype(np.int64), 0, self.raster.shape[0] - 1)
        return self.raster[iy, ix]

    def scene(self, session: int = 0) -> Scene:
        """Ray-castable scene of ``session`` (0 = the first drive); cached."""
        if session < 0:
            raise WorldError(f"session must be >= 0, got {session}")
        if session not in self._scenes:
            self._scenes[session] = self._build_scene(session)
        return self._scenes[session]

    def traffic(self, session: int, time_s: float, around: np.ndarray, radius: float = 90.0, clear: float = 9.0) -> Scene | None:
        """The moving cars of ``session`` at ``time_s`` within ``radius`` m of ``around`` (x, y),
        leaving ``clear`` m free around it (the ego car's own space); None when there are none.

        Each street carries a few cars per lane and direction at steady speeds, wrapping at
        the town's edge; they are the same for every sensor, drawn from (seed, session).
        """
        if session not in self._traffic:
            self._traffic[session] = traffic_cars(self, session)
        cars = self._traffic[session]
        if len(cars) == 0:
            return None
        axis, coord, direction, off, s0, v, lo, length = (cars[:, k] for k in range(8))
        along = lo + np.mod(s0 + direction * v * time_s, length)
        across = coord + np.where(axis == 0, direction, -direction) * off
        x = np.where(axis == 0, across, along)
        y = np.where(axis == 0, along, across)
        d = np.hypot(x - around[0], y - around[1])
        near = np.nonzero((d < radius) & (d > clear))[0]
        if len(near) == 0:
            return None
        tris, mat, obj = traffic_mesh(cars[near], x[near], y[near], self.ground_height)
        return Scene(tris, mat, obj, np.full(len(near), Kind.CAR, np.int8), np.zeros((len(near), 5), np.float32))

    def changes(self, session: int) -> dict[str, int]:
        """How session ``session`` differs from session 0 (counts), for reports and tests."""
        trees = sum(1 for t in self.trees if t.removed_from <= session)
        signs = sum(1 for s in self.signs if s.removed_from <= session)
        c0 = {i: p for i, p in enumerate(car_states(self.seed, self.car_spots, 0)) if p is not None}
        ck = {i: p for i, p in enumerate(car_states(self.seed, self.car_spots, session)) if p is not None}
        moved = sum(1 for i in c0.keys() & ck.keys() if c0[i] != ck[i])
        return {
            "trees_removed": trees,
            "signs_removed": signs,
            "cars_removed": len(c0.keys() - ck.keys()),
            "cars_new": len(ck.keys() - c0.keys()),
            "cars_moved": moved,
        }

    # ----------------------------------------------------------------- build
    @classmethod
    def generate(cls, seed: int, blocks: tuple[int, int] = (4, 4)) -> Town:
        """The town of ``seed`` with ``blocks`` (nx, ny) blocks between streets (plus a margin ring)."""
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise WorldError(f"town seed must be a non-negative integer, got {seed!r}")
        nx, ny = blocks
        if nx < 2 or ny < 2:
            raise WorldError(f"a town needs at least 2x2 blocks, got {blocks}")
        return _Generator(int(seed), nx, ny).run()

    def _build_scene(self, session: int) -> Scene:
        parts = [self.static]
        parts += [t.part for t in self.trees if t.removed_from > session]
        parts += [s.part for s in self.signs if s.removed_from > session]
        mb = MeshBuilder()
        base = len(self.obj_kind)
        n_cars = 0
        for state in car_states(self.seed, self.car_spots, session):
            if state is None:
                continue
            add_car(mb, state, self.ground_height, base + n_cars)
            n_cars += 1
        if n_cars:
            t, _, m, o = mb.build()
            parts.append(_Part(t, m, o))
        kinds = np.concatenate([self.obj_kind, np.full(n_cars, Kind.CAR, np.int8)])
        params = np.concatenate([self.obj_params, np.zeros((n_cars, self.obj_params.shape[1]), np.float32)])
        return Scene(
            triangles=np.concatenate([p.tris for p in parts]),
            material=np.concatenate([p.mat for p in parts]),
            tri_object=np.concatenate([p.obj for p in parts]),
            obj_kind=kinds,
            obj_params=params,
        )


# --------------------------------------------------------------------- generator
class _Generator:
    """Builds a :class:`Town`; separate random streams per feature keep features independent.

    The grid, ground and paint are built here; lots (town_lots.py) and street furniture
    (town_furniture.py) are functions taking this generator.
    """

    def __init__(self, seed: int, nx: int, ny: int) -> None:
        self.seed = seed
        self.nx, self.ny = nx, ny
        ss = np.random.SeedSequence([seed, 4242])
        names = ["layout", "ground", "lots", "buildings", "furniture", "trees", "signs", "fences"]
        self.rngs = dict(zip(names, (np.random.default_rng(s) for s in ss.spawn(len(names)))))
        self.static = MeshBuilder()
        self.kinds: list[int] = []
        self.params: list[tuple[float, float, float, float, float]] = []
        self.trees: list[_Removable] = []
        self.signs: list[_Removable] = []
        self.spots: list[tuple[float, float, float, int]] = []

    def new_object(self, kind: Kind, params: tuple[float, float, float, float, float] = (0, 0, 0, 0, 0)) -> int:
        self.kinds.append(int(kind))
        self.params.append(params)
        return len(self.kinds) - 1

    def run(self) -> Town:
        r = self.rngs["layout"]
        self.x_roads = self._roads("x", self.nx, r)
        self.y_roads = self._roads("y", self.ny, r)
        xs = [q.coord for q in self.x_roads]
        ys = [q.coord for q in self.y_roads]
        self.extent = (xs[0] - MARGIN, xs[-1] + MARGIN, ys[0] - MARGIN, ys[-1] + MARGIN)
        g = self.rngs["ground"]
        slope = g.uniform(0.005, 0.025)
        ang = g.uniform(0, 2 * math.pi)
        self.ground_coef = (
            slope * math.cos(ang), slope * math.sin(ang), g.uniform(0.3, 0.9),
            g.uniform(25, 45), g.uniform(25, 45), g.uniform(0, 6.3), g.uniform(0, 6.3),
        )
        self.town = Town(
            seed=self.seed, x_roads=self.x_roads, y_roads=self.y_roads, extent=self.extent,
            ground_coef=self.ground_coef, raster=np.zeros((1, 1), np.uint8), raster_origin=(0.0, 0.0),
            static=_Part(np.zeros((0, 3, 3), np.float32), np.zeros(0, np.int16), np.zeros(0, np.int32)),
            trees=[], signs=[], car_spots=np.zeros((0, 4)), obj_kind=np.zeros(0, np.int8),
            obj_params=np.zeros((0, 5), np.float32),
        )
        self.h = self.town.ground_height
        self._raster()
        self._ground()
        self._blocks()
        furnish_streets(self)
        t, _, m, o = self.static.build()
        self.town.static = _Part(t, m, o)
        self.town.raster = self.raster
        self.town.raster_origin = (self.extent[0] - 20.0, self.extent[2] - 20.0)
        self.town.trees = self.trees
        self.town.signs = self.signs
        self.town.car_spots = np.array(self.spots, dtype=np.float64).reshape(-1, 4)
        self.town.obj_kind = np.array(self.kinds, np.int8)
        self.town.obj_params = np.array(self.params, np.float32).reshape(-1, 5)
        return self.town

    def _roads(self, axis: str, n: int, r: np.random.Generator) -> list[Road]:
        pitch = r.uniform(42.0, 62.0, n)
        coords = np.concatenate([[0.0], np.cumsum(pitch)])
        coords -= coords.mean()
        centre = (n + 1) // 2
        roads = []
        for k, c in enumerate(coords):
            # the loop drives one street a lane apart: the central east-west street has two lanes
            lanes = 2 if (axis == "y" and k == centre) or r.random() < 0.4 else 1
            roads.append(Road(axis, float(c), float(r.uniform(2.9, 3.3)), bool(r.random() < 0.85),
                              float(r.uniform(2.0, 3.5)), lanes))
        return roads

    # ------------------------------------------------------------- ground paint
    def _raster(self) -> None:
        x0, x1, y0, y1 = self.extent
        ox, oy = x0 - 20.0, y0 - 20.0
        w = int(math.ceil((x1 - x0 + 40.0) / RASTER_RES))
        hgt = int(math.ceil((y1 - y0 + 40.0) / RASTER_RES))
        self.raster = np.full((hgt, w), Mat.GRASS, np.uint8)
        self.rx = ox + (np.arange(w) + 0.5) * RASTER_RES
        self.ry = oy + (np.arange(hgt) + 0.5) * RASTER_RES
        self.ox, self.oy = ox, oy

    def paint(self, xa: float, xb: float, ya: float, yb: float, mat: int, mask: Any = None) -> None:
        """Paint the rectangle [xa, xb] x [ya, yb]; ``mask(xc, yc)`` may thin it (dashes, stripes)."""
        ia = max(int((min(xa, xb) - self.ox) / RASTER_RES), 0)
        ib = min(int((max(xa, xb) - self.ox) / RASTER_RES) + 1, self.raster.shape[1])
        ja = max(int((min(ya, yb) - self.oy) / RASTER_RES), 0)
        jb = min(int((max(ya, yb) - self.oy) / RASTER_RES) + 1, self.raster.shape[0])
        if ia >= ib or ja >= jb:
            return
        sub = self.raster[ja:jb, ia:ib]
        if mask is None:
            sub[:] = mat
        else:
            sub[np.broadcast_to(mask(self.rx[None, ia:ib], self.ry[ja:jb, None]), sub.shape)] = mat

    def _ground(self) -> None:
        x0, x1, y0, y1 = self.extent
        xg = np.linspace(x0 - 20, x1 + 20, int((x1 - x0 + 40) / 4.0) + 1)
        yg = np.linspace(y0 - 20, y1 + 20, int((y1 - y0 + 40) / 4.0) + 1)
        xx, yy = np.meshgrid(xg, yg)
        obj = self.new_object(Kind.GROUND)
        self.static.add(grid(xg, yg, self.h(xx, yy)), Mat.GROUND, obj)
        # roads: asphalt and paint
        for road, cross in ((q, self.y_roads) for q in self.x_roads):
            self._paint_road(road, cross)
        for road, cross in ((q, self.x_roads) for q in self.y_roads):
            self._paint_road(road, cross)

    def _paint_road(self, road: Road, cross: list[Road]) -> None:
        """Asphalt, centre double line, dashed lane lines, edge lines, stop lines, crosswalks."""
        ext = self.extent
        lo, hi = (ext[2] - 20, ext[3] + 20) if road.axis == "x" else (ext[0] - 20, ext[1] + 20)
        c, hc, lw, nl = road.coord, road.half_carriage, road.lane_width, road.lanes

        def rect(a: float, b: float, s0: float, s1: float, mat: int, mask: Any = None) -> None:
            # a, b across the road (offsets from the centre line), s0, s1 along it
            if road.axis == "x":
                self.paint(c + a, c + b, s0, s1, mat, mask)
            else:
                self.paint(s0, s1, c + a, c + b, mat, None if mask is None else (lambda x, y: mask(y, x)))

        rect(-hc, hc, lo, hi, Mat.ASPHALT)
        # pieces between intersections
        edges = [lo] + [v for q in cross for v in (q.coord - q.half_carriage, q.coord + q.half_carriage)] + [hi]
        rng = self.rngs["layout"]
        for k in range(0, len(edges), 2):
            s0, s1 = edges[k], edges[k + 1]
            if s1 - s0 < 4:
                continue
            a0, a1 = s0 + (0 if k == 0 else 0.5), s1 - (0 if k == len(edges) - 2 else 0.5)
            for sgn in (-1, 1):
                rect(sgn * 0.1, sgn * 0.22, a0, a1, Mat.MARKING)
                rect(sgn * (nl * lw - 0.07), sgn * (nl * lw + 0.08), a0, a1, Mat.MARKING)
                if nl > 1:
                    rect(sgn * (lw - 0.06), sgn * (lw + 0.06), a0, a1, Mat.MARKING, lambda u, v, a0=a0: np.mod(v - a0, 9.0) < 3.0)
            # stop lines and crosswalks at the intersection ends of this piece
            for end, sgn in ((s1, 1), (s0, -1)):
                if (sgn == 1 and k == len(edges) - 2) or (sgn == -1 and k == 0):
                    continue
                # traffic arriving at `end` drives on its right: +across for sgn=+1 on an x road
                side = 1 if road.axis == "x" else -1
                rect(0 if sgn * side > 0 else -nl * lw, nl * lw if sgn * side > 0 else 0,
                     end - sgn * 4.0 - 0.2, end - sgn * 4.0 + 0.2, Mat.MARKING)
                if rng.random() < 0.6:
                    rect(-nl * lw, nl * lw, min(end - sgn * 0.8, end - sgn * 3.4), max(end - sgn * 0.8, end - sgn * 3.4),
                         Mat.MARKING, lambda u, v: np.mod(u, 1.0) < 0.5)

    # ------------------------------------------------------------- blocks (lots: town_lots.py)
    def bounds(self, roads: list[Road], lo: float, hi: float) -> list[tuple[float, float, Road | None, Road | None]]:
        """Slab intervals between consecutive roads (curb to curb), with the roads on each side."""
        out = []
        prev_edge, prev_road = lo, None
        for q in roads:
            out.append((prev_edge, q.coord - q.half_carriage, prev_road, q))
            prev_edge, prev_road = q.coord + q.half_carriage, q
        out.append((prev_edge, hi, prev_road, None))
        return out

    def _blocks(self) -> None:
        ext = self.extent
        for bx0, bx1, left, right in self.bounds(self.x_roads, ext[0], ext[1]):
            for by0, by1, below, above in self.bounds(self.y_roads, ext[2], ext[3]):
                self._slab(bx0, bx1, by0, by1)
                ix0 = bx0 + (left.sidewalk if left else 0.0)
                ix1 = bx1 - (right.sidewalk if right else 0.0)
                iy0 = by0 + (below.sidewalk if below else 0.0)
                iy1 = by1 - (above.sidewalk if above else 0.0)
                self.paint(bx0, bx1, by0, by1, Mat.SIDEWALK)
                self.paint(ix0, ix1, iy0, iy1, Mat.PAVING)
                fill_lots(self, ix0, ix1, iy0, iy1, below is not None, above is not None)

    def _slab(self, x0: float, x1: float, y0: float, y1: float) -> None:
        """The raised sidewalk/lot area of a block with its curb faces."""
        nx = max(int((x1 - x0) / 4.0), 1) + 1
        ny = max(int((y1 - y0) / 4.0), 1) + 1
        xg, yg = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
        xx, yy = np.meshgrid(xg, yg)
        obj = 0  # part of the ground object
        self.static.add(grid(xg, yg, self.h(xx, yy) + CURB_HEIGHT), Mat.GROUND, obj)
        for xa, ya, xb, yb, n in ((x0, y0, x1, y0, nx), (x1, y0, x1, y1, ny), (x1, y1, x0, y1, nx), (x0, y1, x0, y0, ny)):
            t = np.linspace(0, 1, n)
            px, py = xa + (xb - xa) * t, ya + (yb - ya) * t
            zb = self.h(px, py)
            v = np.concatenate([np.c_[px, py, zb - 0.05], np.c_[px, py, zb + CURB_HEIGHT]])
            i = np.arange(n - 1)
            f = np.concatenate([np.stack([i, i + 1, i + 1 + n], 1), np.stack([i, i + 1 + n, i + n], 1)])
            self.static.add((v, f), Mat.CURB, obj)
