"""The one interface every dataset source implements: a :class:`Sequence` of scans with poses.

A dataset module (KITTI, nuScenes, NCLT, synthetic, rosbag) turns its files into one or more
``Sequence`` objects; protocols (which frames form the database, which are queries) are
:class:`EvalSplit` objects built from them. Training and evaluation only see these two types.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["Sequence", "EvalSplit", "DatasetError"]


class DatasetError(ValueError):
    """A dataset folder is missing, incomplete or malformed."""


@dataclass
class Sequence:
    """One drive (a KITTI sequence, an NCLT session, a synthetic session, a bag).

    ``poses`` are LiDAR poses (F, 4, 4) in one world frame, z up; ``stamps_s`` (F,) seconds;
    ``load(i)`` reads scan ``i`` as a :class:`Cloud` in the sensor frame.
    """

    name: str
    sensor: SensorConfig
    poses: np.ndarray
    stamps_s: np.ndarray
    load: Callable[[int], Cloud]
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float64)
        self.stamps_s = np.asarray(self.stamps_s, dtype=np.float64)
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise DatasetError(f"{self.name}: poses must be (F, 4, 4), got {self.poses.shape}")
        if self.stamps_s.shape != (self.poses.shape[0],):
            raise DatasetError(f"{self.name}: {self.stamps_s.shape[0]} stamps for {self.poses.shape[0]} poses")

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    def __getitem__(self, i: int) -> Cloud:
        return self.load(int(i))

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


@dataclass
class EvalSplit:
    """A place-recognition protocol instance: database frames and query frames.

    ``database`` and ``queries`` may be the same sequence (KITTI 00: the database is the frames
    older than a gap before each query, ``causal_gap_frames``). A query's top-1 is correct
    within ``positive_radius`` metres of it; queries with no database frame that close are left
    out by the evaluation.
    """

    name: str
    database: Sequence
    db_idx: np.ndarray
    queries: Sequence
    q_idx: np.ndarray
    positive_radius: float = 9.0
    causal_gap_frames: int | None = None
