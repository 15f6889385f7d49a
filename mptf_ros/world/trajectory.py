"""Drives through the town: routes on the street grid, a realistic speed profile, LiDAR poses,
drifting odometry, and the ground truth of revisits.

Routes keep to the right (two lanes each way) and never make U-turns. The ``loop`` route is
a 12-street cycle around three blocks that passes one street northbound and later southbound
(opposite-direction revisits), one street eastbound in the right lane and later in the left
lane (a lane's lateral offset) and every intersection several times (same-direction
revisits); it repeats with the lanes swapped. Sessions drive the same cycle, odd sessions in
reverse, starting elsewhere and with other lanes. ``tour`` is a seeded random walk over the
whole grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mptf_ros.world.town import Town, WorldError
from mptf_ros.world.town_parts import LANES_PER_DIR

__all__ = ["OdomDrift", "Path", "plan_route", "drive_poses", "drift_odometry", "revisit_pairs", "query_category",
           "ROUTES"]

ROUTES = ("loop", "tour")

# the loop cycle on local nodes (i, j) around a centre node (see module doc)
_LOOP = [(1, 0), (1, 1), (0, 1), (0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (1, 0), (1, -1), (0, -1), (0, 0)]
# lane (0 = right lane, 1 = left lane) of each edge of the cycle in even laps; odd laps swap edges 3 and 11
_LOOP_LANES = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1]


@dataclass(frozen=True)
class OdomDrift:
    """Odometry error: a yaw-rate bias (deg/s) and a scale error on travelled distance (fraction)."""

    yaw_rate_bias_deg_s: float = 0.08
    scale_error: float = 0.01

    @classmethod
    def coerce(cls, value: OdomDrift | tuple[float, float] | float | None) -> OdomDrift:
        if value is None:
            return cls(0.0, 0.0)
        if isinstance(value, OdomDrift):
            return value
        if isinstance(value, (int, float)):
            return cls(float(value), 0.0)
        try:
            a, b = value
        except (TypeError, ValueError) as err:
            raise WorldError(f"odom_drift must be OdomDrift, (yaw_rate_bias_deg_s, scale_error) or None, got {value!r}") from err
        return cls(float(a), float(b))


@dataclass
class Path:
    """A densely sampled planar path: positions (M, 2), heading (M,), arc length (M,), curvature (M,)."""

    xy: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    curvature: np.ndarray


def _node_xy(town: Town, i: int, j: int) -> np.ndarray:
    return np.array([town.x_roads[i].coord, town.y_roads[j].coord])


def _lane_offset(town: Town, a: tuple[int, int], b: tuple[int, int], lane: int) -> float:
    road = town.x_roads[a[0]] if a[0] == b[0] else town.y_roads[a[1]]
    if lane not in range(LANES_PER_DIR):
        raise WorldError(f"lane must be 0..{LANES_PER_DIR - 1}, got {lane}")
    lane = min(lane, road.lanes - 1)  # one-lane streets: everybody in the one lane
    return (road.lanes - 0.5 - lane) * road.lane_width


def plan_route(town: Town, route: str = "loop", session: int = 0, length_m: float = 1000.0, seed: int = 0) -> tuple[list[tuple[int, int]], list[int]]:
    """Node sequence and per-edge lanes covering at least ``length_m`` metres."""
    nx, ny = len(town.x_roads), len(town.y_roads)
    if route == "loop":
        ci, cj = nx // 2, ny // 2
        ci = min(max(ci, 1), nx - 2)
        cj = min(max(cj, 1), ny - 2)
        cyc = [(ci - 1 + i, cj + j) for i, j in _LOOP]
        reverse = session % 2 == 1
        start = (3 * session) % len(cyc)
        flip = (session // 2) % 2 == 1
        nodes: list[tuple[int, int]] = []
        lanes: list[int] = []
        lap = 0
        total = 0.0
        while total < length_m or len(nodes) < 2:
            seq = list(range(len(cyc)))
            lane_cycle = list(_LOOP_LANES)
            if lap % 2 == 1:
                lane_cycle[3], lane_cycle[11] = lane_cycle[11], lane_cycle[3]
            for k in seq:
                e = (start + k) % len(cyc)
                if reverse:
                    a, b = cyc[(-e) % len(cyc)], cyc[(-e - 1) % len(cyc)]
                    lane = lane_cycle[(-e - 1) % len(cyc)]
                else:
                    a, b = cyc[e], cyc[(e + 1) % len(cyc)]
                    lane = lane_cycle[e]
                if flip:
                    lane = 1 - lane
                if not nodes:
                    nodes.append(a)
                nodes.append(b)
                lanes.append(lane)
                total += float(np.linalg.norm(_node_xy(town, *a) - _node_xy(town, *b)))
            lap += 1
        return nodes, lanes
    if route == "tour":
        rng = np.random.default_rng([town.seed, 505, session, seed])
        cur = (int(rng.integers(1, nx - 1)), int(rng.integers(1, ny - 1)))
        prev: tuple[int, int] | None = None
        visits: dict[tuple[int, int], int] = {}
        nodes, lanes, total = [cur], [], 0.0
        while total < length_m:
            opts = [(cur[0] + di, cur[1] + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
            opts = [q for q in opts if 0 <= q[0] < nx and 0 <= q[1] < ny and q != prev]
            w = np.array([1.0 / (1 + visits.get((cur, q), 0)) for q in opts])
            nxt = opts[int(rng.choice(len(opts), p=w / w.sum()))]
            visits[(cur, nxt)] = visits.get((cur, nxt), 0) + 1
            lanes.append(int(rng.random() < 0.3))
            total += float(np.linalg.norm(_node_xy(town, *cur) - _node_xy(town, *nxt)))
            prev, cur = cur, nxt
            nodes.append(cur)
        return nodes, lanes
    raise WorldError(f"unknown route {route!r}; choose one of {ROUTES}")


def build_path(town: Town, nodes: list[tuple[int, int]], lanes: list[int], step: float = 0.1) -> Path:
    """Lane-offset polyline through ``nodes`` with filleted corners, sampled every ``step`` m."""
    segs = []
    for k in range(len(nodes) - 1):
        a, b = nodes[k], nodes[k + 1]
        pa, pb = _node_xy(town, *a), _node_xy(town, *b)
        u = (pb - pa) / np.linalg.norm(pb - pa)
        right = np.array([u[1], -u[0]])
        off = _lane_offset(town, a, b, lanes[k])
        segs.append((pa + right * off, pb + right * off, u))
    # corner points: intersections of consecutive offset lines
    pts = [segs[0][0]]
    dirs = []
    for k in range(len(segs) - 1):
        p1, _, u1 = segs[k]
        p2, _, u2 = segs[k + 1]
        cross = u1[0] * u2[1] - u1[1] * u2[0]
        if abs(cross) < 1e-9:  # straight on: lane change at the node
            pts.append(0.5 * (segs[k][1] + p2))
        else:
            t = ((p2[0] - p1[0]) * u2[1] - (p2[1] - p1[1]) * u2[0]) / cross
            pts.append(p1 + u1 * t)
        dirs.append((u1, u2, cross))
    pts.append(segs[-1][1])
    out_xy, out_k = [pts[0][None, :]], [np.zeros(1)]
    cur = pts[0]
    for k in range(1, len(pts) - 1):
        u1, u2, cross = dirs[k - 1]
        corner = pts[k]
        if abs(cross) < 1e-9:
            seg_end = corner
            arc_xy = np.zeros((0, 2))
            arc_k = np.zeros(0)
        else:
            radius = 7.5 if cross < 0 else 11.0  # right turns are tighter
            phi = math.acos(float(np.clip(np.dot(u1, u2), -1, 1)))
            tlen = radius * math.tan(phi / 2)
            seg_end = corner - u1 * tlen
            centre = seg_end + np.sign(cross) * np.array([-u1[1], u1[0]]) * radius
            a0 = math.atan2(seg_end[1] - centre[1], seg_end[0] - centre[0])
            n_arc = max(int(radius * phi / step), 2)
            ang = a0 + np.sign(cross) * np.linspace(0, phi, n_arc)
            arc_xy = centre + radius * np.stack([np.cos(ang), np.sin(ang)], 1)
            arc_k = np.full(n_arc, 1.0 / radius)
            corner_next = corner + u2 * tlen
            arc_xy[-1] = corner_next
        line = _line(cur, seg_end, step)
        out_xy += [line, arc_xy]
        out_k += [np.zeros(len(line)), arc_k]
        cur = arc_xy[-1] if len(arc_xy) else seg_end
    line = _line(cur, pts[-1], step)
    out_xy.append(line)
    out_k.append(np.zeros(len(line)))
    xy = np.concatenate(out_xy)
    kap = np.concatenate(out_k)
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6]
    xy, kap = xy[keep], kap[keep]
    ds = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(ds)]
    d = np.gradient(xy, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return Path(xy, heading, s, kap)


def _line(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    n = max(int(np.linalg.norm(b - a) / step), 1)
    return a + (b - a) * (np.arange(1, n + 1) / n)[:, None]


def drive_poses(town: Town, path: Path, n_frames: int, rate_hz: float, mount_height: float,
                cruise: float = 9.5, seed: int = 0, time_offset_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR poses (F, 4, 4) and times (F,) s of a drive along ``path`` sampled at ``rate_hz``.

    Speed: ``cruise`` m/s with slow variation, limited by 2.5 m/s^2 lateral acceleration in turns
    and 2 m/s^2 braking/acceleration. Roll and pitch follow the ground slope.
    """
    rng = np.random.default_rng([town.seed, 606, seed])
    s = path.s
    phase = rng.uniform(0, 2 * np.pi, 2)
    v = cruise + 0.6 * np.sin(s / 90.0 + phase[0]) + 0.3 * np.sin(s / 23.0 + phase[1])
    with np.errstate(divide="ignore"):
        v_turn = np.sqrt(2.5 / np.maximum(path.curvature, 1e-9))
    v = np.minimum(v, v_turn)
    ds = np.diff(s, prepend=0.0)
    a_max = 2.0
    for k in range(1, len(v)):  # acceleration limit
        v[k] = min(v[k], math.sqrt(v[k - 1] ** 2 + 2 * a_max * ds[k]))
    for k in range(len(v) - 2, -1, -1):  # braking limit
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2 * a_max * ds[k + 1]))
    t = np.r_[0.0, np.cumsum(np.diff(s) / np.maximum(0.5 * (v[1:] + v[:-1]), 0.5))]
    times = np.arange(n_frames) / rate_hz + time_offset_s
    if times[-1] > t[-1]:
        raise WorldError(f"route too short for {n_frames} frames ({t[-1]:.0f} s of driving)")
    sf = np.interp(times, t, s)
    x = np.interp(sf, s, path.xy[:, 0])
    y = np.interp(sf, s, path.xy[:, 1])
    yaw = np.interp(sf, s, path.heading)
    gx, gy = town.ground_gradient(x, y)
    c, sn = np.cos(yaw), np.sin(yaw)
    pitch = -np.arctan(gx * c + gy * sn)
    roll = np.arctan(-gx * sn + gy * c)
    z = town.ground_height(x, y) + mount_height
    poses = np.stack([_pose(x[k], y[k], z[k], roll[k], pitch[k], yaw[k]) for k in range(n_frames)])
    return poses, times


def _pose(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
    T[:3, 3] = (x, y, z)
    return T


def drift_odometry(poses: np.ndarray, times: np.ndarray, drift: OdomDrift) -> np.ndarray:
    """Odometry poses: the true increments with their translation scaled by (1 + scale_error)
    and a yaw of ``yaw_rate_bias * dt`` added to each; starts at the true first pose."""
    poses = np.asarray(poses, dtype=np.float64)
    out = np.empty_like(poses)
    out[0] = poses[0]
    bias = math.radians(drift.yaw_rate_bias_deg_s)
    for k in range(1, len(poses)):
        inc = np.linalg.inv(poses[k - 1]) @ poses[k]
        inc[:3, 3] *= 1.0 + drift.scale_error
        a = bias * float(times[k] - times[k - 1])
        rz = np.eye(4)
        rz[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
        out[k] = out[k - 1] @ inc @ rz
    return out


def revisit_pairs(poses: np.ndarray, radius: float = 9.0, min_gap_s: float = 30.0, stamps_s: np.ndarray | None = None,
                  nearest_only: bool = True) -> np.ndarray:
    """Ground-truth revisits: (query i, earlier match j) with the LiDAR positions within ``radius``
    metres (horizontal) and j at least ``min_gap_s`` seconds before i, whatever the direction of
    travel. ``stamps_s`` default: 10 Hz frames. ``nearest_only`` keeps the nearest j per query."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise WorldError(f"poses must be (F, 4, 4), got {poses.shape}")
    n = len(poses)
    st = np.arange(n) / 10.0 if stamps_s is None else np.asarray(stamps_s, dtype=np.float64)
    if st.shape != (n,):
        raise WorldError(f"stamps_s must have one stamp per pose ({n}), got {st.shape}")
    from scipy.spatial import cKDTree

    xy = poses[:, :2, 3]
    tree = cKDTree(xy)
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    i = np.maximum(pairs[:, 0], pairs[:, 1])
    j = np.minimum(pairs[:, 0], pairs[:, 1])
    ok = st[i] - st[j] >= min_gap_s
    i, j = i[ok], j[ok]
    if len(i) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if not nearest_only:
        order = np.lexsort((j, i))
        return np.stack([i[order], j[order]], 1).astype(np.int64)
    d = np.linalg.norm(xy[i] - xy[j], axis=1)
    order = np.lexsort((d, i))
    i, j = i[order], j[order]
    first = np.r_[True, i[1:] != i[:-1]]
    return np.stack([i[first], j[first]], 1).astype(np.int64)


def query_category(query_pose: np.ndarray, match_pose: np.ndarray, lateral_threshold: float = 2.0) -> str:
    """``opposite_direction`` when the headings differ by more than 90 deg, else ``lateral_offset``
    when the match lies at least ``lateral_threshold`` m to the side of the query, else
    ``same_direction``."""
    q = np.asarray(query_pose, dtype=np.float64)
    m = np.asarray(match_pose, dtype=np.float64)
    fq, fm = q[:2, 0], m[:2, 0]
    if float(np.dot(fq, fm)) < 0.0:
        return "opposite_direction"
    left = np.array([-fq[1], fq[0]]) / max(float(np.linalg.norm(fq)), 1e-12)
    if abs(float(np.dot(m[:2, 3] - q[:2, 3], left))) >= lateral_threshold:
        return "lateral_offset"
    return "same_direction"
