"""nuScenes LIDAR_TOP keyframes and the LCPR place-recognition protocol.

Frames (as LCPR's ``gen_info.py``): every keyframe (2 Hz ``sample``) of the scenes recorded at
one location, from ``v1.0-trainval`` then ``v1.0-test`` (whichever exist under the data root),
scenes in ``scene.json`` order, samples along each scene's chain. The LiDAR pose is
``ego_pose @ calibrated_sensor`` (global frame, z up); scans are ``samples/LIDAR_TOP/*.pcd.bin``.

The protocol (LCPR's ``gen_index.py``), as plain functions over positions so that it is tested
without the dataset:

- database: greedy over all frames of the location in that order, a frame joins when its
  nearest database frame is farther than 1 m (:func:`~mptf_ros.datasets.splits.greedy_spacing`);
- Boston Seaport (``bs``): the other frames are queries, training queries when recorded less
  than 105 days after the location's first frame, else held out; a seeded 25 % of the held-out
  ones are validation queries, the rest test queries;
- Singapore One-North (``son``, zero-shot) and the other Singapore maps: all other frames are
  test queries;
- every query set keeps only queries with a database frame closer than 9 m.

Positions for the split are the ego (rear axle) x, y, as LCPR uses them; they are kept in
``Sequence.meta["ego_xy"]``. LCPR's validation draw used Python's ``random``; ours is a seeded
numpy draw, so the val/test partition (not the database, nor train vs held-out) differs from
LCPR's index files.

The metadata tables are read directly from their JSON files (no extra dependency). With
``backend="devkit"`` the official ``nuscenes-devkit`` (``pip install nuscenes-devkit``; it pins
``numpy<2``) is used instead.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.datasets.base import DatasetError, EvalSplit, Sequence
from mptf_ros.datasets.scanfiles import ScanFiles
from mptf_ros.datasets.splits import greedy_spacing, planar, within_radius
from mptf_ros.poses import rotation_from_quat
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "LOCATIONS",
    "BS_SEPARATE_DAYS",
    "quaternion_matrix",
    "NuScenesTables",
    "load_nuscenes_location",
    "LCPRSplit",
    "lcpr_database",
    "lcpr_boston_split",
    "lcpr_zero_shot_split",
    "lcpr_protocol",
]

#: LCPR's abbreviations of the nuScenes map locations.
LOCATIONS = {
    "bs": "boston-seaport",
    "son": "singapore-onenorth",
    "shv": "singapore-hollandvillage",
    "sq": "singapore-queenstown",
}
#: Boston Seaport: frames recorded this many days after the first are held out (LCPR).
BS_SEPARATE_DAYS = 105.0
VERSIONS = ("v1.0-trainval", "v1.0-test")
_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log")


def quaternion_matrix(q_wxyz: Any) -> np.ndarray:
    """3x3 rotation of a nuScenes quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    return rotation_from_quat(x, y, z, w)


def _transform(record: dict) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quaternion_matrix(record["rotation"])
    t[:3, 3] = np.asarray(record["translation"], dtype=np.float64)
    return t


class NuScenesTables:
    """The few nuScenes tables the protocol needs, read from ``DATAROOT/VERSION/*.json``, with
    the devkit's access pattern: ``.scene`` (list) and ``.get(table, token)``; samples carry
    ``data["LIDAR_TOP"]`` like the devkit's."""

    def __init__(self, dataroot: str | Path, version: str) -> None:
        folder = Path(dataroot) / version
        self.dataroot, self.version = str(dataroot), version
        self._by_token: dict[str, dict[str, dict]] = {}
        for table in _TABLES:
            path = folder / f"{table}.json"
            try:
                rows = json.loads(path.read_text())
            except (OSError, ValueError) as err:
                raise DatasetError(f"cannot read nuScenes table {path}: {err}") from err
            self._by_token[table] = {r["token"]: r for r in rows}
            if table == "scene":
                self.scene = rows
        channels = {t: r["channel"] for t, r in self._by_token["sensor"].items()}
        calib = self._by_token["calibrated_sensor"]
        for sample in self._by_token["sample"].values():
            sample.setdefault("data", {})
        for sd in self._by_token["sample_data"].values():
            if not sd.get("is_key_frame") or not sd.get("sample_token"):
                continue
            channel = channels[calib[sd["calibrated_sensor_token"]]["sensor_token"]]
            self._by_token["sample"][sd["sample_token"]]["data"][channel] = sd["token"]

    def get(self, table: str, token: str) -> dict:
        try:
            return self._by_token[table][token]
        except KeyError as err:
            raise DatasetError(f"nuScenes {self.version}: no {table} with token {token}") from err


def _open(dataroot: Path, version: str, backend: str) -> Any:
    if backend == "json":
        return NuScenesTables(dataroot, version)
    if backend == "devkit":
        try:
            from nuscenes.nuscenes import NuScenes
        except ImportError as err:
            raise DatasetError(
                "backend='devkit' needs the nuScenes devkit: `pip install nuscenes-devkit` "
                "(or use the default backend='json', which reads the same tables)"
            ) from err
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    raise ValueError(f"unknown nuScenes backend {backend!r}; choose 'json' or 'devkit'")


def load_nuscenes_location(
    dataroot: str | Path,
    location: str,
    versions: tuple[str, ...] | None = None,
    backend: str = "json",
    sensor: SensorConfig | None = None,
) -> Sequence:
    """All LIDAR_TOP keyframes of one location (``bs``/``son``/... or the full name) as a
    :class:`Sequence`, in LCPR order. ``versions`` default: those of ``v1.0-trainval``,
    ``v1.0-test`` present under ``dataroot``."""
    dataroot = Path(dataroot)
    full = LOCATIONS.get(location, location)
    if full not in LOCATIONS.values():
        raise ValueError(f"unknown nuScenes location {location!r}; choose one of {sorted(LOCATIONS)} or {sorted(LOCATIONS.values())}")
    if versions is None:
        versions = tuple(v for v in VERSIONS if (dataroot / v).is_dir())
        if not versions:
            raise DatasetError(f"{dataroot}: none of {VERSIONS} found (pass versions=('v1.0-mini',) for the mini split)")
    poses, ego_xy, stamps_us, files, scenes = [], [], [], [], []
    for version in versions:
        nusc = _open(dataroot, version, backend)
        for scene in nusc.scene:
            if nusc.get("log", scene["log_token"])["location"] != full:
                continue
            token = scene["first_sample_token"]
            while token:
                sample = nusc.get("sample", token)
                sd_token = sample["data"].get("LIDAR_TOP")
                if sd_token is None:
                    raise DatasetError(f"nuScenes {version}: sample {token} has no LIDAR_TOP keyframe")
                sd = nusc.get("sample_data", sd_token)
                ego = _transform(nusc.get("ego_pose", sd["ego_pose_token"]))
                calib = _transform(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))
                poses.append(ego @ calib)
                ego_xy.append(ego[:2, 3])
                stamps_us.append(int(sd["timestamp"]))
                files.append(dataroot / sd["filename"])
                scenes.append(scene["name"])
                token = sample["next"]
    if not poses:
        raise DatasetError(f"{dataroot}: no scene recorded at {full} in {list(versions)}")
    stamps_us_arr = np.asarray(stamps_us, dtype=np.int64)

    load = ScanFiles(files, "nuscenes", stamps_us_arr * 1000)
    abbr = {v: k for k, v in LOCATIONS.items()}[full]
    meta = {
        "root": str(dataroot),
        "location": full,
        "ego_xy": np.asarray(ego_xy),
        "stamps_us": stamps_us_arr,
        "scene": np.asarray(scenes),
        "files": [str(f) for f in files],
    }
    return Sequence(
        name=f"nuscenes-{abbr}",
        sensor=sensor or SensorConfig.nuscenes(),
        poses=np.stack(poses),
        stamps_s=stamps_us_arr * 1e-6,
        load=load,
        meta=meta,
    )


@dataclass
class LCPRSplit:
    """Database and query index sets of one LCPR location (indices into its frames)."""

    database: np.ndarray
    queries: dict[str, np.ndarray]


def lcpr_database(xy: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """LCPR's database: greedy in frame order with ``spacing`` metres (1 m)."""
    return greedy_spacing(xy, spacing)


def _keep_near(xy: np.ndarray, db: np.ndarray, q: np.ndarray, radius: float) -> np.ndarray:
    q = np.sort(np.asarray(q, dtype=np.int64))
    if len(q) == 0:
        return q
    return q[within_radius(xy[q], xy[db], radius)]


def lcpr_boston_split(
    xy: np.ndarray,
    stamps_s: np.ndarray,
    spacing: float = 1.0,
    radius: float = 9.0,
    separate_days: float = BS_SEPARATE_DAYS,
    val_fraction: float = 0.25,
    seed: int = 1,
) -> LCPRSplit:
    """Boston Seaport: database over all frames; non-database frames before ``separate_days``
    (from the first frame) are training queries, the later ones validation (a seeded
    ``val_fraction``) and test queries; each kept only within ``radius`` of the database."""
    xy = planar(xy)
    stamps_s = np.asarray(stamps_s, dtype=np.float64)
    if stamps_s.shape != (len(xy),):
        raise ValueError(f"{len(stamps_s)} stamps for {len(xy)} positions")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    db = lcpr_database(xy, spacing)
    rest = np.setdiff1d(np.arange(len(xy)), db)
    days = (stamps_s - stamps_s.min()) / 86400.0
    train = rest[days[rest] < separate_days]
    held = rest[days[rest] >= separate_days]
    rng = np.random.default_rng(seed)
    val = np.sort(rng.choice(held, size=int(len(held) * val_fraction), replace=False)) if len(held) else held
    test = np.setdiff1d(held, val)
    return LCPRSplit(
        database=db,
        queries={name: _keep_near(xy, db, q, radius) for name, q in (("train", train), ("val", val), ("test", test))},
    )


def lcpr_zero_shot_split(xy: np.ndarray, spacing: float = 1.0, radius: float = 9.0) -> LCPRSplit:
    """A zero-shot location (Singapore One-North): database as in Boston, every other frame a
    test query, kept only within ``radius`` of the database."""
    xy = planar(xy)
    db = lcpr_database(xy, spacing)
    rest = np.setdiff1d(np.arange(len(xy)), db)
    return LCPRSplit(database=db, queries={"test": _keep_near(xy, db, rest, radius)})


def lcpr_protocol(
    dataroot: str | Path,
    locations: tuple[str, ...] = ("bs", "son"),
    splits: tuple[str, ...] | None = None,
    versions: tuple[str, ...] | None = None,
    backend: str = "json",
    spacing: float = 1.0,
    radius: float = 9.0,
) -> list[EvalSplit]:
    """The LCPR splits as :class:`EvalSplit` objects named ``nuscenes:bs_train``,
    ``nuscenes:bs_val``, ``nuscenes:bs_test``, ``nuscenes:son_test`` (``splits`` filters by
    the part after the colon). Boston Seaport gets train/val/test, other locations test only."""
    out: list[EvalSplit] = []
    for loc in locations:
        seq = load_nuscenes_location(dataroot, loc, versions=versions, backend=backend)
        abbr = seq.name.split("-", 1)[1]
        xy = seq.meta["ego_xy"]
        if abbr == "bs":
            parts = lcpr_boston_split(xy, seq.stamps_s, spacing=spacing, radius=radius)
        else:
            parts = lcpr_zero_shot_split(xy, spacing=spacing, radius=radius)
        for part, q in parts.queries.items():
            key = f"{abbr}_{part}"
            if splits is not None and key not in splits:
                continue
            out.append(
                EvalSplit(
                    name=f"nuscenes:{key}",
                    database=seq,
                    db_idx=parts.database,
                    queries=seq,
                    q_idx=q,
                    positive_radius=radius,
                )
            )
    if splits is not None and not out:
        raise ValueError(f"no LCPR split among {list(splits)} for locations {list(locations)}")
    return out
