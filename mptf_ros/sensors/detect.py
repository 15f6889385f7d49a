"""``sensor: auto``: which sensor preset a stream of clouds comes from (no ROS import).

Evidence, strongest first:

1. the beam count: the ring (or channel) field's values, else the rows of an organized cloud
   (ouster-ros publishes one row per beam), else the peaks of the elevation histogram;
2. the elevations: per ring the median elevation of its returns, or the histogram's peaks,
   compared with each preset's beams (:mod:`mptf_ros.sensors.lidar_specs`), and the span of the
   returns against the preset's top and bottom beams; only returns beyond 2.5 m count (the
   nuScenes car's own roof returns lie within 1 m, and close returns carry the beam origins'
   offsets from the sensor origin);
3. the intensity range: 0..1 (KITTI's scaled reflectance) against 0..255 (the drivers).

Presets with the same beams (nuscenes and hdl32e, kitti and hdl64e) are told apart by the
intensity range and the driver's field layout; otherwise the first of
:data:`~mptf_ros.sensors.sensor_config.SENSOR_PRESETS` wins. NCLT's HDL-32E, stored with its own axes,
has no beam table here: its returns' span (+4..-35 deg) identifies it.

:func:`check_model_fits` refuses a model that does not fit the detected sensor: one outside
the envelope of the sensors the file was trained on (its ``trained_sensors``), or for older
files of one geometry, another geometry (rows, field of view). The caller decides what to do with the :class:`Detection` (log it, use it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from mptf_ros.sensors.lidar_specs import LIDAR_SPECS
from mptf_ros.sensors.pointcloud import Cloud, kept_field_values
from mptf_ros.sensors.sensor_config import SENSOR_PRESETS, SensorConfig

__all__ = ["Detection", "CloudLayout", "RING_FIELDS", "ring_values", "detect_sensor", "detect_from_msgs",
           "check_model_fits", "trained_envelope", "geometry_fits", "preload", "ENVELOPE_TOL_DEG"]

#: Field names drivers give the beam index (Velodyne, Ouster, Hesai, RoboSense, nuScenes: ring).
RING_FIELDS = ("ring", "channel", "laser_id")
#: Returns closer than this (m) are left out of the elevation evidence.
NEAR_M = 2.5
# The dataset presets' sensors (nclt: no beam table, its returns' span instead).
_DATASET_BEAMS = {"nuscenes": "hdl32e", "kitti": "hdl64e"}
_NCLT_SPAN = (4.0, -35.0)
# Largest cost of a preset that still fits (degrees of elevation misfit, roughly).
_MAX_COST = 4.0


class Detection(NamedTuple):
    """The preset picked and why, e.g. ``("nuscenes", "32 rings, elevations +10.6..-30.6 deg,
    intensity 0..255 -> nuscenes")``."""

    preset: str
    reason: str

    @property
    def sensor(self) -> SensorConfig:
        return SensorConfig.preset(self.preset)


@dataclass(frozen=True)
class CloudLayout:
    """What the decoder sees of a PointCloud2 besides the points: field names and datatypes,
    the rows of an organized cloud, the point step."""

    fields: tuple[tuple[str, int], ...] = ()
    height: int = 1
    point_step: int = 0

    @classmethod
    def from_msg(cls, msg: Any) -> CloudLayout:
        return cls(tuple((str(f.name), int(f.datatype)) for f in msg.fields), int(msg.height), int(msg.point_step))

    @property
    def family(self) -> str | None:
        """The driver family the fields suggest: ``ouster``, ``hesai``, ``velodyne``,
        ``nuscenes`` or None."""
        names = {n for n, _ in self.fields}
        types = dict(self.fields)
        if {"reflectivity", "ambient"} <= names:
            return "ouster"
        if "ring" in names and types.get("timestamp") == 8:
            return "hesai"
        if "ring" in names and "time" in names:
            return "velodyne"
        if [n for n, _ in self.fields] == ["x", "y", "z", "intensity", "ring"] and types["ring"] == 7:
            return "nuscenes"
        return None


def ring_values(msg: Any, intensity_field: str | None = "intensity") -> np.ndarray | None:
    """The ring (channel) of every point :func:`~mptf_ros.sensors.pointcloud.cloud_from_msg` keeps, in
    its order (int64), or None when the message has no ring field
    (:func:`~mptf_ros.sensors.pointcloud.kept_field_values`)."""
    by_name = {f.name: f for f in msg.fields}
    ring = next((n for n in RING_FIELDS if n in by_name), None)
    if ring is None:
        return None
    return kept_field_values(msg, ring, intensity_field)[0].astype(np.int64)


# ------------------------------------------------------------------------------ evidence
@dataclass(frozen=True)
class _Candidate:
    name: str
    beams: int
    top: float
    bottom: float
    elevations: tuple[float, ...] | None
    intensity_max: float
    family: str | None


def _candidates() -> list[_Candidate]:
    out = []
    for name in SENSOR_PRESETS:
        cfg = SensorConfig.preset(name)
        spec = LIDAR_SPECS.get(_DATASET_BEAMS.get(name, name))
        family = "nuscenes" if name == "nuscenes" else (spec.layout if spec is not None and name in LIDAR_SPECS else None)
        if spec is not None:
            out.append(_Candidate(name, spec.beams, spec.top, spec.bottom, spec.elevations_deg, cfg.intensity_max, family))
        else:  # nclt
            out.append(_Candidate(name, cfg.height, _NCLT_SPAN[0], _NCLT_SPAN[1], None, cfg.intensity_max, family))
    return out


def preload() -> None:
    """Import what detection needs (scipy's peak finding and assignment take seconds to
    import): the node calls this at start, so its first cloud is not delayed."""
    import scipy.optimize  # noqa: F401
    import scipy.signal  # noqa: F401


def _elevations(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.linalg.norm(xyz.astype(np.float64), axis=1)
    far = r >= NEAR_M
    return np.degrees(np.arcsin(np.clip(xyz[far, 2] / r[far], -1.0, 1.0))), far


def _histogram_beams(el: np.ndarray) -> np.ndarray | None:
    """Elevations of the histogram's peaks when the returns sit on sharp beams, else None
    (beams blurred by the lasers' offsets from the sensor origin, as on KITTI's HDL-64E)."""
    from scipy.signal import find_peaks

    edges = np.arange(float(el.min()) - 0.05, float(el.max()) + 0.1, 0.02)
    h, _ = np.histogram(el, edges)
    s = np.convolve(h, np.ones(3) / 3.0, mode="same")
    # peaks at least 0.12 deg apart (the densest beams: Pandar64's 1/6 deg), standing out of
    # the valleys beside them
    idx, _ = find_peaks(s, distance=6, prominence=max(3.0, 0.02 * float(s.max())))
    if len(idx) < 8:
        return None
    peaks = 0.5 * (edges[idx] + edges[idx + 1])
    sample = el[:: max(1, len(el) // 20000)]
    near = np.abs(sample[:, None] - peaks[None, :]).min(axis=1)
    return peaks if float(np.mean(near < 0.08)) > 0.6 else None


def _intensity_class(intensity: np.ndarray) -> tuple[float | None, str]:
    """(the intensity_max it fits: 1.0, 255.0 or None, a description)."""
    if intensity.size == 0 or not np.any(intensity):
        return None, "no intensity"
    lo, hi = float(intensity.min()), float(intensity.max())
    if hi <= 1.0:
        return 1.0, f"intensity {lo:g}..{hi:g}"
    if hi <= 255.0:
        return 255.0, f"intensity {lo:g}..{hi:g}"
    return -1.0, (f"intensity {lo:g}..{hi:g} (raw counts: Ouster's signal? the presets expect reflectivity 0..255: "
                  "intensity_field auto or reflectivity)")


def _cost(c: _Candidate, beams: int | None, beams_known: bool, top: float, bottom: float,
          observed_beams: np.ndarray | None, imax: float | None, ring_beams: dict[int, float] | None = None) -> float:
    """How badly preset ``c`` explains the evidence (about degrees of elevation misfit).
    ``ring_beams``: median elevation per ring index; ``observed_beams``: histogram peaks."""
    cost = 0.0
    if beams is not None:
        if beams_known and beams != c.beams:
            return np.inf
        if not beams_known:
            cost += abs(np.log2(beams / c.beams))
    # returns above the top (below the bottom) beam cannot be, 0.7 deg left for the beam
    # origins' offsets; fewer than the preset's can (sky, ground close by, the own vehicle)
    cost += max(0.0, top - c.top - 0.7) + max(0.0, c.bottom - bottom - 0.7)
    if ring_beams and c.elevations is not None:
        # ring k is the k-th beam from the top (Ouster, Hesai) or from the bottom (Velodyne,
        # nuScenes): whichever numbering fits better
        exp = np.sort(np.asarray(c.elevations))[::-1]
        k = np.array(sorted(ring_beams))
        obs = np.array([ring_beams[i] for i in k])
        k = np.minimum(k, len(exp) - 1)
        cost += min(float(np.median(np.abs(obs - exp[k]))), float(np.median(np.abs(obs - exp[::-1][k]))))
    elif observed_beams is not None and c.elevations is not None:
        # the histogram's peaks one to one onto the preset's beams within the returns' span
        # (beams beyond it may see nothing: sky, ground close by); unpaired ones cost 1 deg
        from scipy.optimize import linear_sum_assignment

        exp = np.asarray(c.elevations)
        exp = exp[(exp <= top + 0.7) & (exp >= bottom - 0.7)]
        if len(exp) == 0:
            return np.inf
        d = np.minimum(np.abs(observed_beams[:, None] - exp[None, :]), 1.0)
        rows, cols = linear_sum_assignment(d)
        cost += (float(d[rows, cols].sum()) + abs(len(exp) - len(observed_beams))) / max(len(exp), len(observed_beams))
    if not ring_beams:
        cost += 0.15 * (max(0.0, c.top - top) + max(0.0, bottom - c.bottom))
    if imax is not None and imax != c.intensity_max:
        cost += 1.0
    return cost


def detect_sensor(clouds: Cloud | Sequence[Cloud], rings: np.ndarray | Sequence[np.ndarray | None] | None = None,
                  layout: CloudLayout | None = None) -> Detection:
    """Pick the preset of ``clouds`` (one or the first few of a stream). ``rings``: the ring
    values of each cloud's points (:func:`ring_values`), when the clouds have them;
    ``layout``: the messages' :class:`CloudLayout`. Raises ``ValueError`` (one line) when no
    preset fits or the clouds hold too few returns."""
    cl = [clouds] if isinstance(clouds, Cloud) else list(clouds)
    if not cl:
        raise ValueError("sensor detection needs at least one cloud")
    rl: list[np.ndarray | None] = [None] * len(cl)
    if rings is not None:
        rl = [rings] if isinstance(rings, np.ndarray) else list(rings)  # type: ignore[list-item]
        if len(rl) != len(cl) or any(r is not None and len(r) != len(c) for r, c in zip(rl, cl)):
            raise ValueError("rings must give one ring value per point of every cloud")
    xyz = np.concatenate([c.xyz for c in cl])
    intensity = np.concatenate([c.intensity for c in cl])
    el, far = _elevations(xyz)
    if len(el) < 500:
        raise ValueError(f"cannot detect the sensor: only {len(el)} returns beyond {NEAR_M:g} m in {len(cl)} cloud(s)")
    top, bottom = float(np.percentile(el, 99.9)), float(np.percentile(el, 0.1))
    known = sorted({c.beams for c in _candidates()})
    beams: int | None = None
    beams_known = False
    observed: np.ndarray | None = None
    ring_beams: dict[int, float] | None = None
    ring_all = [r for r in rl if r is not None]
    if ring_all:
        ring = np.concatenate([np.asarray(r).astype(np.int64) for r in ring_all])
        n = int(ring.max()) + 1 if ring.size else 0
        beams = next((k for k in known if k >= n), None)
        if beams is None or n < 1:
            raise ValueError(f"no sensor preset has {n} beams (ring values 0..{n - 1}); presets have {known}")
        beams_known = True
        how = f"{len(np.unique(ring))} rings"
        ring_far = np.concatenate([np.asarray(r).astype(np.int64)[_elevations(c.xyz)[1]] for r, c in zip(rl, cl)
                                   if r is not None])
        el_r = np.concatenate([_elevations(c.xyz)[0] for r, c in zip(rl, cl) if r is not None])
        ring_beams = {int(k): float(np.median(el_r[ring_far == k])) for k in np.unique(ring_far)
                      if (ring_far == k).sum() >= 5}
    elif layout is not None and layout.height > 1:
        beams = next((k for k in known if k >= layout.height), None)
        if beams is None:
            raise ValueError(f"no sensor preset has {layout.height} beams (an organized cloud of {layout.height} rows)")
        beams_known = True
        how = f"{layout.height} rows"
    else:
        observed = _histogram_beams(el)
        if observed is not None:
            beams = len(observed)
            how = f"{beams} beams in the elevation histogram"
        else:
            how = "beams blurred in the elevation histogram"
    imax, ihow = _intensity_class(intensity)
    costs = {c.name: _cost(c, beams, beams_known, top, bottom, observed, imax, ring_beams) for c in _candidates()}
    family = layout.family if layout is not None else None
    best = min(costs.values())
    evidence = f"{how}, elevations {top:+.1f}..{bottom:+.1f} deg, {ihow}"
    if not np.isfinite(best) or best > _MAX_COST:
        closest = min(costs, key=costs.get)  # type: ignore[arg-type]
        raise ValueError(f"no sensor preset fits the clouds ({evidence}; closest: {closest}); "
                         f"set sensor to a preset of {', '.join(SENSOR_PRESETS)}")
    tied = [n for n in SENSOR_PRESETS if costs[n] <= best + 1e-9]
    fam = {c.name: c.family for c in _candidates()}
    pick = next((n for n in tied if family is not None and fam[n] == family), tied[0])
    return Detection(pick, f"{evidence} -> {pick}")


def detect_from_msgs(msgs: Sequence[Any], intensity_field: str | None = "intensity") -> Detection:
    """:func:`detect_sensor` on the first PointCloud2 messages of a stream (rclpy or rosbags)."""
    from mptf_ros.sensors.pointcloud import cloud_from_msg

    if not msgs:
        raise ValueError("sensor detection needs at least one PointCloud2 message")
    clouds = [cloud_from_msg(m, intensity_field) for m in msgs]
    rings = [ring_values(m, intensity_field) for m in msgs]
    return detect_sensor(clouds, rings if all(r is not None for r in rings) else None, CloudLayout.from_msg(msgs[0]))


#: Slack (degrees) of the field-of-view edges of a model's trained envelope.
ENVELOPE_TOL_DEG = 1.0
#: What a refusal tells the user to do.
REFUSAL_ADVICE = "train a model for it (mptf train, models/README.md) and set model_path, or use descriptor scan_context"


def trained_envelope(trained: Sequence[dict[str, Any]]) -> tuple[tuple[int, int], tuple[float, float], tuple[float, float]]:
    """``((fewest, most beams), (lowest, highest fov_up), (lowest, highest fov_down))`` of a model
    file's ``trained_sensors`` records (:func:`~mptf_ros.sensors.sensor_config.beam_geometry`)."""
    if not trained:
        raise ValueError("an empty list of trained sensors has no envelope")
    beams = [int(t["beams"]) for t in trained]
    up = [float(t["fov_up"]) for t in trained]
    down = [float(t["fov_down"]) for t in trained]
    return (min(beams), max(beams)), (min(up), max(up)), (min(down), max(down))


def check_model_fits(model_sensor: SensorConfig, detected: SensorConfig,
                     trained: Sequence[dict[str, Any]] | None = None, model_name: str | None = None) -> str | None:
    """None when a model made for ``model_sensor`` may run on clouds of ``detected``; else the
    one-line refusal (naming the sensor, the model ``model_name`` and what to do).

    ``trained``: the model file's ``trained_sensors`` (every sensor of its training data). The
    views are projected into the model's own grid whatever the LiDAR, so the clouds fit when
    their sensor lies within the envelope of those: its beams between the fewest and the most
    trained, and each edge of its field of view within the range of the trained edges,
    :data:`ENVELOPE_TOL_DEG` of slack; a datasheet LiDAR inside it is served without training.

    Without ``trained`` (files of one geometry): the same rows, and each edge of the field of
    view within two of the model's rows (at least 1 deg) of the detected sensor's, so every beam
    lands within about two rows of where the model saw it in training (the nuScenes model on an
    HDL-32E, a KITTI model on an HDL-64E driver's clouds)."""
    name = model_name or model_sensor.name
    cloud = f"{detected.name} ({detected.height} beams, {detected.fov_up:+g}..{detected.fov_down:+g} deg)"
    if trained:
        (b0, b1), (u0, u1), (d0, d1) = trained_envelope(trained)
        tol = ENVELOPE_TOL_DEG
        if (b0 <= detected.height <= b1 and u0 - tol <= detected.fov_up <= u1 + tol
                and d0 - tol <= detected.fov_down <= d1 + tol):
            return None
        return (f"model {name} was trained for {b0}-{b1} beams with the top of the field of view at {u0:+g}..{u1:+g} "
                f"deg and the bottom at {d0:+g}..{d1:+g} deg ({len(trained)} sensors); the clouds' sensor {cloud} lies "
                f"outside: {REFUSAL_ADVICE}")
    if geometry_fits(model_sensor, detected):
        return None
    return (f"model {name} was made for {model_sensor.name} ({model_sensor.height} rows, {model_sensor.fov_up:+g}.."
            f"{model_sensor.fov_down:+g} deg) and does not fit the clouds' sensor {cloud}: {REFUSAL_ADVICE}")


def geometry_fits(expected: SensorConfig, found: SensorConfig) -> bool:
    """Whether clouds of ``found`` have the geometry of ``expected``: the same rows, and each
    edge of the field of view within two of ``expected``'s rows (at least 1 deg)."""
    tol = max(1.0, 2.0 * (expected.fov_up - expected.fov_down) / expected.height)
    up, down = found.fov_up - expected.fov_up, found.fov_down - expected.fov_down
    return found.height == expected.height and abs(up) <= tol and abs(down) <= tol
