"""Any bag with a PointCloud2 topic and an Odometry topic as a :class:`Sequence`.

Read with ``rosbags.highlevel.AnyReader``: rosbag2 folders (MCAP or SQLite 3), bare ``.mcap``
/ ``.db3`` files and ROS 1 ``.bag`` files; messages without embedded definitions are decoded
with the ROS 2 Jazzy type store.

- The cloud topic is the bag's only ``sensor_msgs/msg/PointCloud2`` topic unless named; with
  several, a ``ValueError`` lists them. The same rule picks the ``nav_msgs/msg/Odometry``
  topic; a bag without one is refused (training and evaluation need poses), naming the
  topics it has.
- Each cloud gets the odometry message nearest its header stamp; clouds with no odometry
  within ``max_gap_s`` (the node's ``odom_tolerance_s`` by default) are dropped (counted in
  ``meta["dropped_clouds"]``). The LiDAR pose is ``T_odom_child @ lidar_to_base`` (the
  sensor mounting: x, y, z, roll, pitch, yaw or 4x4); odometry messages with a quaternion
  without a direction are refused and counted (``meta["refused_poses"]``), as the node does.
- ``load(i)`` reads the i-th kept cloud lazily (one bag seek, decoded with
  :func:`~mptf_ros.sensors.pointcloud.cloud_from_msg`); ``in_memory=True`` keeps the serialized clouds
  in memory instead, for small bags read many times.

:class:`BagClouds` streams the same bag in order for ``mptf replay``, ``mptf slam`` and the
live bench: the same reader, topic rule, pose reading and stamp matching, with odometry
optional and the ground truth beside it.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.datasets.base import DatasetError, Sequence
from mptf_ros.poses import ODOM_TOLERANCE_S, PoseBuffer, pose_from_xyzrpy, pose_of_msg, stamp_ns
from mptf_ros.sensors.pointcloud import Cloud, cloud_from_msg
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = [
    "POINTCLOUD2",
    "ODOMETRY",
    "BAG_SUFFIXES",
    "is_bag",
    "find_bags",
    "ODOMETRY_TYPES",
    "BagClouds",
    "mounting_matrix",
    "pick_topic",
    "match_stamps",
    "open_bag",
    "read_pose_track",
    "load_rosbag_sequence",
]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
ODOMETRY_TYPES = (ODOMETRY, "geometry_msgs/msg/PoseStamped")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (with ``metadata.yaml``) or a bag file (.bag, .mcap, .db3)."""
    path = Path(path)
    return (path.is_dir() and (path / "metadata.yaml").exists()) or (path.is_file() and path.suffix in BAG_SUFFIXES)


def _natural(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def find_bags(root: str | Path) -> list[Path]:
    """``root`` itself when it is a bag, else the bags directly inside it, in natural name
    order (``session_2`` before ``session_10``)."""
    root = Path(root)
    if is_bag(root):
        return [root]
    if not root.is_dir():
        raise DatasetError(f"{root}: neither a bag nor a folder")
    bags = sorted((p for p in root.iterdir() if is_bag(p)), key=_natural)
    if not bags:
        raise DatasetError(f"{root}: no rosbag2 folder (metadata.yaml) or .bag/.mcap/.db3 file")
    return bags


def mounting_matrix(lidar_to_base: Any) -> np.ndarray:
    """4x4 sensor mounting from None (identity), (x, y, z, roll, pitch, yaw) or a 4x4."""
    if lidar_to_base is None:
        return np.eye(4)
    arr = np.asarray(lidar_to_base, dtype=np.float64)
    if arr.shape == (4, 4):
        return arr
    if arr.shape == (6,):
        return pose_from_xyzrpy(arr)
    raise ValueError(f"lidar_to_base must be (x, y, z, roll, pitch, yaw) or 4x4, got shape {arr.shape}")


def pick_topic(topics: dict[str, str], msgtype: str, wanted: str | None, path: Path) -> str | None:
    """The topic of ``msgtype`` to read: ``wanted`` (checked), else the only one; None when the
    bag has none; ``ValueError`` listing them when it has several."""
    of_type = sorted(t for t, m in topics.items() if m == msgtype)
    if wanted is not None:
        if wanted not in topics:
            raise ValueError(f"{path}: no topic {wanted!r}; topics: {_listing(topics)}")
        if topics[wanted] != msgtype:
            raise ValueError(f"{path}: topic {wanted!r} is {topics[wanted]}, not {msgtype}")
        return wanted
    if len(of_type) > 1:
        raise ValueError(f"{path}: several {msgtype} topics {of_type}; name the one to read: {', '.join(of_type)}")
    return of_type[0] if of_type else None


def _listing(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"


def match_stamps(query_ns: np.ndarray, ref_ns: np.ndarray, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """For each query stamp the index of the nearest reference stamp (ties: the earlier) and
    whether it lies within ``max_gap_ns``. ``ref_ns`` must be sorted."""
    query_ns = np.asarray(query_ns, dtype=np.int64)
    ref_ns = np.asarray(ref_ns, dtype=np.int64)
    if len(ref_ns) == 0:
        return np.zeros(len(query_ns), dtype=np.int64), np.zeros(len(query_ns), dtype=bool)
    hi = np.clip(np.searchsorted(ref_ns, query_ns), 0, len(ref_ns) - 1)
    lo = np.clip(hi - 1, 0, len(ref_ns) - 1)
    pick = np.where(np.abs(ref_ns[lo] - query_ns) <= np.abs(ref_ns[hi] - query_ns), lo, hi)
    return pick, np.abs(ref_ns[pick] - query_ns) <= max_gap_ns


def _stamp_ns(msg: Any, fallback: int) -> int:
    ns = stamp_ns(msg.header)
    return ns if ns > 0 else int(fallback)


def open_bag(path: Path) -> Any:
    """A ``rosbags`` AnyReader of the bag (a context manager), the ROS 2 Jazzy type store for
    messages without embedded definitions."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY))


def read_pose_track(reader: Any, topic: str, mount: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The LiDAR poses ``T @ mount`` of an Odometry or PoseStamped topic, sorted by header
    stamp: ``(stamps_ns, poses (N, 4, 4), refused)``. A pose whose quaternion has no direction
    or that is not finite is refused and counted, never used."""
    stamps, poses, refused = [], [], 0
    for conn, log_ns, raw in reader.messages(connections=[c for c in reader.connections if c.topic == topic]):
        msg = reader.deserialize(raw, conn.msgtype)
        try:
            pose = pose_of_msg(msg) @ mount
        except ValueError:  # a quaternion without a direction (zeros, NaN)
            pose = None
        if pose is None or not np.all(np.isfinite(pose)):
            refused += 1
            continue
        stamps.append(_stamp_ns(msg, log_ns))
        poses.append(pose)
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
    return (np.asarray(stamps, dtype=np.int64)[order],
            np.stack(poses)[order] if poses else np.zeros((0, 4, 4)), refused)


class _BagClouds:
    """Reads the i-th indexed cloud: one reader per process (safe after fork), one seek by the
    message's log time (and its rank among messages sharing that time)."""

    def __init__(self, path: Path, topic: str, log_ns: np.ndarray, rank: np.ndarray, intensity_field: str | None):
        self.path, self.topic = path, topic
        self.log_ns, self.rank = log_ns, rank
        self.intensity_field = intensity_field
        self.raw: list[bytes] | None = None
        self._reader: Any = None
        self._pid = -1

    def _open(self) -> Any:
        if self._reader is None or self._pid != os.getpid():
            reader = open_bag(self.path)
            reader.open()
            self._reader, self._pid = reader, os.getpid()
        return self._reader

    def __call__(self, i: int) -> Cloud:
        reader = self._open()
        conns = [c for c in reader.connections if c.topic == self.topic]
        if self.raw is not None:
            data, msgtype = self.raw[i], conns[0].msgtype
        else:
            t = int(self.log_ns[i])
            found = [(c, raw) for c, _, raw in reader.messages(connections=conns, start=t, stop=t + 1)]
            if len(found) <= self.rank[i]:
                raise DatasetError(f"{self.path}: cloud {i} on {self.topic} at {t} ns not found again")
            conn, data = found[int(self.rank[i])]
            msgtype = conn.msgtype
        try:
            return cloud_from_msg(reader.deserialize(data, msgtype), intensity_field=self.intensity_field)
        except ValueError as err:
            raise DatasetError(f"{self.path}: cloud {i} on {self.topic}: {err}") from err

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_reader"], state["_pid"] = None, -1  # each process opens its own reader
        return state

    def close(self) -> None:
        if self._reader is not None and self._pid == os.getpid():
            self._reader.close()
        self._reader = None


def load_rosbag_sequence(
    path: str | Path,
    sensor: SensorConfig | str | None = None,
    cloud_topic: str | None = None,
    odom_topic: str | None = None,
    lidar_to_base: Any = None,
    max_gap_s: float = ODOM_TOLERANCE_S,
    intensity_field: str | None = "intensity",
    in_memory: bool = False,
) -> Sequence:
    """A bag as a :class:`Sequence` of LiDAR poses from its odometry (see the module doc).

    ``sensor``: a SensorConfig, a preset name, or None for the ``sensor.yaml`` beside the bag
    (as ``mptf simulate`` writes); without any, a ``DatasetError`` asks for one.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"bag {path} does not exist")
    cfg = _sensor(path, sensor)
    mount = mounting_matrix(lidar_to_base)
    try:
        with open_bag(path) as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            ctopic = pick_topic(topics, POINTCLOUD2, cloud_topic, path)
            if ctopic is None:
                raise DatasetError(f"{path}: no {POINTCLOUD2} topic; topics: {_listing(topics)}")
            otopic = pick_topic(topics, ODOMETRY, odom_topic, path)
            if otopic is None:
                raise DatasetError(
                    f"{path}: no {ODOMETRY} topic, and training/evaluation need a pose for every cloud; "
                    f"topics: {_listing(topics)}"
                )
            o_ns, o_T, refused = read_pose_track(reader, otopic, mount)
            cloud_ns, cloud_log, raws = [], [], []
            for conn, log_ns, raw in reader.messages(connections=[c for c in reader.connections if c.topic == ctopic]):
                msg = reader.deserialize(raw, conn.msgtype)
                cloud_ns.append(_stamp_ns(msg, log_ns))
                cloud_log.append(int(log_ns))
                if in_memory:
                    raws.append(bytes(raw))
    except Exception as err:  # rosbags' own reader and deserialization errors
        if type(err).__module__.startswith("rosbags"):
            raise DatasetError(f"cannot read bag {path}: {err}") from err
        raise
    if not cloud_ns:
        raise DatasetError(f"{path}: topic {ctopic} has no messages")
    if not len(o_ns):
        raise DatasetError(f"{path}: topic {otopic} has no usable messages ({refused} refused)")

    c_ns = np.asarray(cloud_ns, dtype=np.int64)
    c_log = np.asarray(cloud_log, dtype=np.int64)
    rank = np.zeros(len(c_log), dtype=np.int64)
    seen: dict[int, int] = {}
    for k, t in enumerate(c_log.tolist()):
        rank[k] = seen.get(t, 0)
        seen[t] = rank[k] + 1
    pick, ok = match_stamps(c_ns, o_ns, int(round(max_gap_s * 1e9)))
    if not ok.any():
        raise DatasetError(
            f"{path}: no cloud on {ctopic} has odometry on {otopic} within {max_gap_s} s (raise max_gap_s?)"
        )
    keep = np.flatnonzero(ok)
    clouds = _BagClouds(path, ctopic, c_log[keep], rank[keep], intensity_field)
    if in_memory:
        clouds.raw = [raws[k] for k in keep.tolist()]
    load: Callable[[int], Cloud] = clouds
    meta = {
        "bag": str(path),
        "cloud_topic": ctopic,
        "odom_topic": otopic,
        "dropped_clouds": int((~ok).sum()),
        "refused_poses": refused,
        "stamps_ns": c_ns[keep],
        "lidar_to_base": mount,
    }
    return Sequence(
        name=path.stem if path.is_file() else path.name,
        sensor=cfg,
        poses=o_T[pick[keep]],
        stamps_s=c_ns[keep] * 1e-9,
        load=load,
        meta=meta,
    )


def _sensor(path: Path, sensor: SensorConfig | str | None) -> SensorConfig:
    if isinstance(sensor, SensorConfig):
        return sensor
    if isinstance(sensor, str):
        return SensorConfig.preset(sensor)
    folder = path if path.is_dir() else path.parent
    for cand in (folder / "sensor.yaml", folder.parent / "sensor.yaml"):
        if cand.exists():
            from mptf_ros.datasets.synthetic import read_sensor_yaml

            return read_sensor_yaml(cand)
    raise DatasetError(f"{path}: which sensor recorded it? pass sensor= (a preset: nuscenes, kitti, nclt) or a SensorConfig")


class BagClouds:
    """The clouds of one bag in order, with their odometry and ground-truth LiDAR poses (when
    asked for): what ``mptf replay``, ``mptf slam`` and the live bench iterate.

    ``topic`` None: the bag's only PointCloud2 topic (several: ``DatasetError`` listing them).
    ``odom_topic`` None: no odometry. ``gt_topic`` None: ``/ground_truth`` when the bag has it.
    Poses are looked up by the cloud's stamp within ``tolerance_s`` (the node's rule,
    :class:`~mptf_ros.poses.PoseBuffer`); ``lidar_to_base`` (x, y, z, roll, pitch, yaw or 4x4)
    turns the odometry's base poses into LiDAR poses. Refused poses are counted in
    ``refused_poses``; malformed clouds in ``bad`` (the first ten messages in ``errors``).
    """

    def __init__(self, path: str | Path, topic: str | None = None, odom_topic: str | None = None,
                 gt_topic: str | None = None, intensity_field: str | None = "intensity",
                 tolerance_s: float = ODOM_TOLERANCE_S, lidar_to_base: Any = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"bag {self.path} not found")
        self.intensity_field = intensity_field
        self.lidar_to_base = mounting_matrix(lidar_to_base)
        self.odom = PoseBuffer(tolerance_s)
        self.gt = PoseBuffer(tolerance_s)
        self.bad = 0
        self.refused_poses = 0
        self.errors: list[str] = []
        try:
            reader = open_bag(self.path)
            reader.open()
        except Exception as err:  # rosbags' own reader errors, unreadable files
            if type(err).__module__.startswith("rosbags") or isinstance(err, (OSError, ValueError)):
                raise DatasetError(f"cannot read bag {self.path}: {err}") from err
            raise
        try:  # one open for the topic listing and the pose tracks
            topics = {c.topic: c.msgtype for c in reader.connections}
            counts: dict[str, int] = {}
            for c in reader.connections:
                counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
            try:
                topic = pick_topic(topics, POINTCLOUD2, topic, self.path)
            except ValueError as err:
                raise DatasetError(f"{err} (--topic)") from err
            if topic is None:
                raise DatasetError(f"bag {self.path} has no {POINTCLOUD2} topic (topics: {sorted(topics)})")
            for name, t in (("odometry", odom_topic), ("ground truth", gt_topic)):
                if t and topics.get(t) not in ODOMETRY_TYPES:
                    raise DatasetError(f"{name} topic {t} is not an Odometry/PoseStamped topic of {self.path} (topics: {sorted(topics)})")
            if gt_topic is None and topics.get("/ground_truth") in ODOMETRY_TYPES:
                gt_topic = "/ground_truth"
            self.topic, self.odom_topic, self.gt_topic = topic, odom_topic or None, gt_topic or None
            self.count = counts[topic]
            for t, buf in ((self.odom_topic, self.odom), (self.gt_topic, self.gt)):
                if t:
                    stamps, poses, refused = read_pose_track(reader, t, self.lidar_to_base)
                    self.refused_poses += refused
                    for ns, pose in zip(stamps.tolist(), poses):
                        buf.add(ns * 1e-9, pose)
        finally:
            reader.close()

    def __len__(self) -> int:
        return self.count

    def messages(self) -> Iterator[tuple[Any, Cloud, np.ndarray | None, np.ndarray | None]]:
        """``(message, cloud, odometry LiDAR pose or None, ground-truth LiDAR pose or None)``
        in bag order; malformed clouds are counted in ``bad`` and skipped."""
        with open_bag(self.path) as reader:
            conns = [c for c in reader.connections if c.topic == self.topic]
            for conn, _, raw in reader.messages(connections=conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    cloud = cloud_from_msg(msg, self.intensity_field)
                except ValueError as err:
                    self.count_malformed(err)
                    continue
                odom = self.odom.lookup(cloud.stamp_s) if self.odom_topic else None
                gt = self.gt.lookup(cloud.stamp_s) if self.gt_topic else None
                yield msg, cloud, odom, gt

    def count_malformed(self, err: Exception) -> None:
        """A cloud that cannot be used: counted in ``bad``, the first ten reasons kept."""
        self.bad += 1
        if len(self.errors) < 10:
            self.errors.append(str(err))

    def __iter__(self) -> Iterator[tuple[Cloud, np.ndarray | None, np.ndarray | None]]:
        """``(cloud, odometry LiDAR pose or None, ground-truth LiDAR pose or None)``."""
        for _, cloud, odom, gt in self.messages():
            yield cloud, odom, gt

    def first_messages(self, n: int = 3) -> list[Any]:
        """The first ``n`` well-formed PointCloud2 messages of the topic (for sensor detection;
        nothing counted)."""
        out: list[Any] = []
        with open_bag(self.path) as reader:
            conns = [c for c in reader.connections if c.topic == self.topic]
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                try:
                    cloud_from_msg(msg, self.intensity_field)
                except ValueError:
                    continue
                out.append(msg)
                if len(out) == n:
                    break
        return out
