"""Spinning LiDAR models matching the ``SensorConfig`` presets, ray cast with Embree.

A model fires ``beams`` lasers at fixed elevations once per azimuth step, starting at the back
and sweeping clockwise seen from above (so the sweep order matches the projection's column
order), with a random start phase per revolution. Each return gets: range noise, random
beam dropout, loss of weak returns (dark or grazing surfaces far away), porous tree crowns
(part of the beams go through), glass that mostly loses or passes the beam, and an intensity
from the material's reflectivity, the incidence angle and the range, plus noise, in the
preset's raw units (0..255 integers, or KITTI's reflectance 0..1 in steps of 0.01).
The nuScenes car roof occludes the lowest beams as on the real vehicle (returns within 1 m).
Besides the dataset cars (nuScenes, KITTI) every datasheet LiDAR of
:mod:`mptf_ros.sensors.lidar_specs` can be simulated (``LidarModel.preset(name)``), roof-mounted on a
car without self-occlusion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from mptf_ros.sensors.lidar_specs import LIDAR_SPECS
from mptf_ros.world.materials import DROPOUT, REFLECTIVITY, RETRO, Kind, Mat
from mptf_ros.world.town import Scene, Town, WorldError

__all__ = ["LidarModel", "Scan", "scan", "WORLD_SENSORS"]

#: Presets the world can simulate: the two dataset cars and every datasheet LiDAR.
WORLD_SENSORS: tuple[str, ...] = ("nuscenes", "kitti", *LIDAR_SPECS)
# Mounting of the datasheet LiDARs: on a car roof, as the dataset cars carry theirs.
_ROOF_HEIGHT = 1.8


@dataclass(frozen=True)
class LidarModel:
    """Geometry and noise of one spinning LiDAR. ``ego_box`` (xmin, xmax, ymin, ymax, ztop) in
    the sensor frame is the part of the own vehicle the lowest beams see, or None;
    ``ego_returns`` whether the sensor reports those returns (nuScenes) or drops them (KITTI);
    ``origin_z`` the height of the beams' origin above the sensor frame's (Ouster's os_sensor
    frame lies below its beams)."""

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_steps: int
    mount_height: float
    scan_rate_hz: float
    max_range: float
    range_noise: float
    dropout: float
    weak_range: float
    intensity_max: float
    ego_box: tuple[float, float, float, float, float] | None = None
    ego_returns: bool = True
    origin_z: float = 0.0

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def rays(self) -> int:
        return self.beams * self.azimuth_steps

    @classmethod
    def nuscenes(cls) -> LidarModel:
        """Velodyne HDL-32E on the nuScenes car: 32 beams +10.67..-30.67 deg, 1084 steps at 20 Hz, 1.84 m."""
        return cls(
            name="nuscenes",
            elevations_deg=LIDAR_SPECS["hdl32e"].elevations_deg,
            azimuth_steps=1084,
            mount_height=1.84,
            scan_rate_hz=20.0,
            max_range=100.0,
            range_noise=0.02,
            dropout=0.02,
            weak_range=30.0,
            intensity_max=255.0,
            ego_box=(-0.5, 0.65, -0.8, 0.8, -0.38),  # fitted to the real scan's blocked share per beam
        )

    @classmethod
    def kitti(cls) -> LidarModel:
        """Velodyne HDL-64E on the KITTI car: 64 beams +2..-24.8 deg, 2000 steps at 10 Hz, 1.73 m."""
        return cls(
            name="kitti",
            elevations_deg=LIDAR_SPECS["hdl64e"].elevations_deg,
            azimuth_steps=2000,
            mount_height=1.73,
            scan_rate_hz=10.0,
            max_range=120.0,
            range_noise=0.02,
            dropout=0.015,
            weak_range=34.0,
            intensity_max=1.0,
            # bonnet and boot: the lowest lasers lose the sectors ahead and behind (as in the real scans)
            ego_box=(-2.3, 1.9, -0.9, 0.9, -0.8),
            ego_returns=False,
        )

    @classmethod
    def from_spec(cls, name: str) -> LidarModel:
        """A datasheet LiDAR of :data:`mptf_ros.sensors.lidar_specs.LIDAR_SPECS` on a car roof: its beams,
        firings per revolution, rate and intensity units; weak returns fade with the square of
        range as on the dataset cars, scaled by the datasheet's range."""
        spec = LIDAR_SPECS[name]
        return cls(
            name=name,
            elevations_deg=spec.elevations_deg,
            azimuth_steps=spec.azimuth_steps,
            mount_height=_ROOF_HEIGHT,
            scan_rate_hz=spec.scan_rate_hz,
            max_range=spec.max_range_m,
            range_noise=0.02,
            dropout=0.02,
            weak_range=30.0 * spec.max_range_m / 100.0,  # the nuScenes HDL-32E: 100 m, weak at 30
            intensity_max=spec.intensity_max,
            origin_z=spec.origin_z_m,
        )

    @classmethod
    def preset(cls, name: str) -> LidarModel:
        """The model of preset ``name``, one of :data:`WORLD_SENSORS`."""
        if name == "nuscenes":
            return cls.nuscenes()
        if name == "kitti":
            return cls.kitti()
        if name in LIDAR_SPECS:
            return cls.from_spec(name)
        raise WorldError(f"no LiDAR model for sensor {name!r}; choose one of {', '.join(WORLD_SENSORS)}")

    def directions(self, phase: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit ray directions in the sensor frame (rays,), in firing order, their ring and column."""
        el = np.radians(np.asarray(self.elevations_deg))
        a = np.arange(self.azimuth_steps)
        az = math.pi - (a + 0.5 + phase) * (2.0 * math.pi / self.azimuth_steps)
        ce, se = np.cos(el), np.sin(el)
        d = np.empty((self.azimuth_steps, self.beams, 3), dtype=np.float64)
        d[..., 0] = np.cos(az)[:, None] * ce[None, :]
        d[..., 1] = np.sin(az)[:, None] * ce[None, :]
        d[..., 2] = se[None, :]
        ring = np.broadcast_to(np.arange(self.beams), (self.azimuth_steps, self.beams)).ravel()
        col = np.broadcast_to(a[:, None], (self.azimuth_steps, self.beams)).ravel()
        return d.reshape(-1, 3), ring, col


@dataclass
class Scan:
    """One revolution: points in the sensor frame and per-point attributes."""

    xyz: np.ndarray  # (N, 3) float32
    intensity: np.ndarray  # (N,) float32, raw units
    ring: np.ndarray  # (N,) uint16, 0 = highest beam
    time: np.ndarray  # (N,) float32, seconds since the start of the sweep
    kind: np.ndarray  # (N,) int8, the object kind hit (materials.Kind); -1 for the ego roof


@lru_cache(maxsize=8)
def _base_directions(model: LidarModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d, ring, col = model.directions(0.0)
    return d.astype(np.float32), ring.copy(), col.copy()


def _ego_hits(model: LidarModel, d: np.ndarray) -> np.ndarray:
    """Distance to the ego roof plane for rays that hit it (inf otherwise)."""
    if model.ego_box is None:
        return np.full(len(d), np.inf)
    x0, x1, y0, y1, zt = model.ego_box
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[:, 2] < -1e-6, zt / d[:, 2], np.inf)
    px, py = d[:, 0] * t, d[:, 1] * t
    inside = (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
    return np.where(inside, t, np.inf)


def scan(town: Town, scene: Scene, model: LidarModel, pose: np.ndarray, rng: np.random.Generator,
         traffic: Scene | None = None, pose_end: np.ndarray | None = None) -> Scan:
    """Simulate one revolution of ``model`` at LiDAR ``pose`` (4x4, town frame) in ``scene``
    (plus the moving cars of ``traffic`` at that moment, when given).

    ``pose_end``, the pose at the end of the sweep, turns on motion distortion: each column
    fires from the pose interpolated at its time, and its points stay in that frame, as a
    driver without motion compensation delivers them (``pose`` is the sweep start).
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise WorldError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}")
    d0, ring, col = _base_directions(model)
    # a random start phase per revolution is a small turn about the sensor's z axis
    a = -float(rng.random()) * (2.0 * math.pi / model.azimuth_steps)
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
    d_s = d0 @ rz.T
    rot, origin = pose[:3, :3], pose[:3, 3] + pose[:3, 2] * model.origin_z
    if pose_end is None:
        d_w = d0 @ (rot @ rz.astype(np.float64)).T.astype(np.float32)
        orig = np.broadcast_to(origin, d0.shape)
    else:
        d_w, orig = _sweep_rays(model, d_s, col, pose, np.asarray(pose_end, dtype=np.float64))
    t_ego = _ego_hits(model, d_s)
    free = ~np.isfinite(t_ego)
    n = len(d_s)
    t = np.full(n, np.inf, dtype=np.float64)
    tri = np.full(n, -1, dtype=np.int64)
    idx = np.nonzero(free)[0]
    tt, tr = scene.cast(orig[idx], d_w[idx], model.max_range)
    t[idx], tri[idx] = tt, tr

    hit = tri >= 0
    mat = np.zeros(n, dtype=np.int64)
    mat[hit] = scene.material[tri[hit]]
    # porous crowns: part of the beams pass through the foliage to what lies behind
    fol = np.nonzero(mat == Mat.FOLIAGE)[0]
    if len(fol):
        through = fol[rng.random(len(fol)) < 0.45]
        if len(through):
            o2 = orig[through] + d_w[through] * (t[through, None] + 0.4)
            t2, tr2 = scene.cast(o2, d_w[through], model.max_range)
            t[through] = t[through] + 0.4 + t2
            tri[through] = tr2
            ok = tr2 >= 0
            mat[through[ok]] = scene.material[tr2[ok]]
            mat[through[~ok]] = 0
    hit = (tri >= 0) & (t < model.max_range)
    hi = np.nonzero(hit)[0]
    ti = tri[hi]
    normals = scene.normals[ti].astype(np.float64)
    kind = scene.obj_kind[scene.tri_object[ti]].astype(np.int8)
    params = scene.obj_params[scene.tri_object[ti]]
    rng_t = t[hi]
    m = mat[hi]
    if traffic is not None and len(traffic):
        cand = idx[_towards(traffic, origin, d_w[idx], t[idx])]
        t3, tr3 = traffic.cast(orig[cand], d_w[cand], model.max_range)
        closer = np.nonzero(t3 < np.where(np.isfinite(t[cand]), t[cand], np.inf))[0]
        if len(closer):
            # rays whose nearest hit is a moving car: merge them into the per-hit arrays
            rays = cand[closer]
            pos = np.full(n, -1, dtype=np.int64)
            pos[hi] = np.arange(len(hi))
            old = pos[rays]
            new = old < 0
            tri3 = tr3[closer]
            hi = np.concatenate([hi, rays[new]])
            normals = np.concatenate([normals, np.zeros((int(new.sum()), 3))])
            kind = np.concatenate([kind, np.zeros(int(new.sum()), np.int8)])
            params = np.concatenate([params, np.zeros((int(new.sum()), params.shape[1]), params.dtype)])
            rng_t = np.concatenate([rng_t, np.zeros(int(new.sum()))])
            m = np.concatenate([m, np.zeros(int(new.sum()), np.int64)])
            slot = np.where(new, len(hi) - int(new.sum()) + np.cumsum(new) - 1, old)
            normals[slot] = traffic.normals[tri3]
            kind[slot] = Kind.CAR
            params[slot] = 0
            rng_t[slot] = t3[closer]
            m[slot] = traffic.material[tri3]
            order = np.argsort(hi, kind="stable")
            hi, normals, kind, params, rng_t, m = hi[order], normals[order], kind[order], params[order], rng_t[order], m[order]
    p_w = orig[hi] + d_w[hi] * rng_t[:, None]
    g = m == Mat.GROUND
    if g.any():
        m[g] = town.ground_material(p_w[g, 0], p_w[g, 1])
    _windows(params, p_w, normals, m, kind)
    cos_i = np.abs(np.einsum("ij,ij->i", normals, d_w[hi]))
    keep = np.ones(len(hi), dtype=bool)
    # glass: most beams are lost or pass into the room behind
    gl = np.nonzero(m == Mat.GLASS)[0]
    if len(gl):
        u = rng.random(len(gl))
        keep[gl[u < 0.5]] = False
        inside = gl[(u >= 0.5) & (u < 0.8)]
        rng_t[inside] += rng.uniform(0.3, 4.0, len(inside))
        m[inside] = Mat.PLASTER
        cos_i[inside] = rng.uniform(0.3, 1.0, len(inside))
    refl = REFLECTIVITY[m].astype(np.float64)
    retro = RETRO[m]
    eff = np.where(retro, 1.0, cos_i)
    # weak returns: received power ~ reflectivity * cos / r^2, lost below the noise floor
    snr = refl * np.maximum(eff, 0.02) * (model.weak_range / np.maximum(rng_t, 1.0)) ** 2
    p_det = (1.0 - np.exp(-snr / 0.02)) * (1.0 - DROPOUT[m]) * (1.0 - model.dropout)
    keep &= rng.random(len(hi)) < p_det
    sel = hi[keep]
    r = rng_t[keep] + rng.normal(0.0, model.range_noise, len(sel))
    xyz = d_s[sel] * r[:, None]
    xyz[:, 2] += model.origin_z
    inten = _intensity(model, refl[keep], eff[keep], r, retro[keep], rng)
    kinds = kind[keep]
    # the ego roof (returns within 1 m, dropped by the projections' min_range)
    ego = np.nonzero(~free)[0] if model.ego_returns else np.zeros(0, dtype=np.int64)
    ego = ego[rng.random(len(ego)) > 0.05]
    e_xyz = d_s[ego] * (t_ego[ego] + rng.normal(0, 0.01, len(ego)))[:, None]
    e_int = _intensity(model, np.full(len(ego), REFLECTIVITY[Mat.EGO]), np.abs(d_s[ego, 2]), t_ego[ego],
                       np.zeros(len(ego), bool), rng)
    # one point per ray at most: scatter into firing order instead of sorting
    valid = np.zeros(n, dtype=bool)
    valid[sel] = True
    valid[ego] = True
    slot = np.cumsum(valid) - 1
    m_out = int(valid.sum())
    out_xyz = np.empty((m_out, 3), dtype=np.float32)
    out_int = np.empty(m_out, dtype=np.float32)
    out_kind = np.empty(m_out, dtype=np.int8)
    out_xyz[slot[sel]] = xyz
    out_xyz[slot[ego]] = e_xyz
    out_int[slot[sel]] = inten
    out_int[slot[ego]] = e_int
    out_kind[slot[sel]] = kinds
    out_kind[slot[ego]] = -1
    rays = np.nonzero(valid)[0]
    return Scan(
        xyz=out_xyz,
        intensity=out_int,
        ring=ring[rays].astype(np.uint16),
        time=col[rays].astype(np.float32) / np.float32(model.azimuth_steps * model.scan_rate_hz),
        kind=out_kind,
    )


def _sweep_rays(model: LidarModel, d_s: np.ndarray, col: np.ndarray, pose: np.ndarray,
                pose_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World directions and origins of every ray when the sensor moves from ``pose`` to
    ``pose_end`` during the sweep (constant velocity, rotation interpolated on its axis)."""
    from scipy.spatial.transform import Rotation

    if pose_end.shape != (4, 4) or not np.all(np.isfinite(pose_end)):
        raise WorldError(f"pose_end must be a finite 4x4 matrix, got shape {pose_end.shape}")
    frac = (np.arange(model.azimuth_steps) + 0.5) / model.azimuth_steps
    rel = pose[:3, :3].T @ pose_end[:3, :3]
    rotvec = Rotation.from_matrix(rel).as_rotvec()
    r_cols = pose[:3, :3] @ Rotation.from_rotvec(frac[:, None] * rotvec).as_matrix()  # (A, 3, 3)
    o_cols = pose[:3, 3] + frac[:, None] * (pose_end[:3, 3] - pose[:3, 3])
    o_cols = o_cols + np.einsum("nij,j->ni", r_cols, np.array([0.0, 0.0, model.origin_z]))
    d_w = np.einsum("nij,nj->ni", r_cols[col], d_s.astype(np.float64)).astype(np.float32)
    return d_w, o_cols[col]


def _towards(objs: Scene, origin: np.ndarray, d: np.ndarray, t_static: np.ndarray) -> np.ndarray:
    """Mask of the rays ``d`` whose bearing falls within the bearing span of some object of
    ``objs`` and whose static hit ``t_static`` lies beyond that object's nearest possible
    distance (a cheap cull before casting against small moving objects)."""
    v = objs.triangles.reshape(-1, 3)[:, :2].astype(np.float64) - origin[:2]
    obj = np.repeat(objs.tri_object, 3)
    bear = np.arctan2(v[:, 1], v[:, 0])
    n = int(obj.max()) + 1
    ref = np.zeros(n)
    ref[obj] = bear  # any vertex of the object as its reference bearing
    rel = np.mod(bear - ref[obj] + np.pi, 2 * np.pi) - np.pi
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, obj, rel)
    np.maximum.at(hi, obj, rel)
    bins = 720
    width = 2 * np.pi / bins
    ray_bin = (np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi) / width).astype(np.int64) % bins
    wide = (hi - lo) > np.pi  # wraps around the sensor: test every ray
    if wide.any():
        return np.ones(len(d), dtype=bool)
    a = np.floor(np.mod(ref + lo, 2 * np.pi) / width).astype(np.int64)
    span = np.ceil((hi - lo) / width).astype(np.int64) + 1
    # nearest possible distance of each object: its nearest vertex less half a car diagonal
    dist = np.full(n, np.inf)
    np.minimum.at(dist, obj, np.hypot(v[:, 0], v[:, 1]))
    dist = np.maximum(dist - 3.0, 0.0)
    near = np.full(bins, np.inf)
    for a0, s0, d0 in zip(a, span, dist):  # at most a few dozen objects
        cols = np.arange(a0, a0 + s0) % bins
        near[cols] = np.minimum(near[cols], d0)
    return (near[ray_bin] < t_static) & (d[:, 2] < 0.12)


def _windows(params: np.ndarray, p: np.ndarray, normals: np.ndarray, m: np.ndarray, kind: np.ndarray) -> None:
    """Facade hits that fall on a window (rows of floors, columns of bays) become glass."""
    wall = (kind == Kind.BUILDING) & (np.abs(normals[:, 2]) < 0.3) & (m != Mat.METAL) & (m != Mat.ROOF)
    if not wall.any():
        return
    w = np.nonzero(wall)[0]
    par = params[w]
    base, fh, bay, wh, wv = (par[:, k] for k in range(5))
    along = np.where(np.abs(normals[w, 0]) > np.abs(normals[w, 1]), p[w, 1], p[w, 0])
    f = np.mod((p[w, 2] - base) / np.maximum(fh, 1e-3), 1.0)
    b = np.mod(along / np.maximum(bay, 1e-3), 1.0)
    win = (np.abs(f - 0.55) < wv / 2) & (np.abs(b - 0.5) < wh / 2) & (p[w, 2] - base > 0.8) & (fh > 0)
    m[w[win]] = Mat.GLASS


NU_GAIN, NU_SPREAD = 65.0, 0.3
KI_GAIN, KI_POW, KI_SPREAD, KI_OFF = 0.62, 0.3, 0.15, 0.08


def _intensity(model: LidarModel, refl: np.ndarray, eff: np.ndarray, r: np.ndarray, retro: np.ndarray,
               rng: np.random.Generator) -> np.ndarray:
    """Raw intensity from reflectivity, incidence and range, with noise, in the preset's units:
    0..255 integers, or KITTI's 0..1 reflectance (intensity_max 1)."""
    base = refl * (0.25 + 0.75 * eff) * (1.0 + 2.0 / (1.0 + 0.25 * r))
    if model.intensity_max > 1.0:
        v = NU_GAIN * base * rng.lognormal(0.0, NU_SPREAD, len(r)) + rng.normal(0.0, 1.0, len(r))
        v = np.where(retro & (refl > 0.9), rng.uniform(150, 255, len(r)), v)
        return np.clip(np.round(v), 0, 255)
    v = KI_GAIN * base**KI_POW * rng.lognormal(0.0, KI_SPREAD, len(r)) - KI_OFF + rng.normal(0.0, 0.03, len(r))
    v = np.where(retro & (refl > 0.9), rng.uniform(0.85, 0.99, len(r)), v)
    return np.clip(np.round(v, 2), 0.0, 0.99)
