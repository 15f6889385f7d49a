"""A picklable ``Sequence.load`` for datasets stored as one scan file per frame.

A plain class rather than a closure, so that a Sequence can be handed to DataLoader worker
processes under any start method (spawn pickles it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mptf_ros.sensors.pointcloud import Cloud, load_scan

__all__ = ["ScanFiles"]


class ScanFiles:
    """``load(i)``: ``load_scan(paths[i], fmt)`` stamped with ``stamps_ns[i]``."""

    def __init__(self, paths: list[Path], fmt: str, stamps_ns: np.ndarray) -> None:
        if len(paths) != len(stamps_ns):
            raise ValueError(f"{len(paths)} scan files for {len(stamps_ns)} stamps")
        self.paths = [Path(p) for p in paths]
        self.fmt = fmt
        self.stamps_ns = np.asarray(stamps_ns, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.paths)

    def __call__(self, i: int) -> Cloud:
        cloud = load_scan(self.paths[i], self.fmt)
        cloud.stamp_ns = int(self.stamps_ns[i])
        return cloud
