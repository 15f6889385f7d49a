"""On-disk input caches: the range image and BEV of every frame, computed once per dataset.

A cache is a folder with ``riv.npy`` (F, 2, H, W) and ``bev.npy`` (F, 4, H, W), float16, opened
as numpy memmaps, plus ``poses.npy``, ``stamps.npy`` and ``meta.json`` (the projection grid as
``sensor``, the sequence's own sensor as ``input_sensor``, BEV kind, frame count, source). An
epoch reads these arrays instead of redoing projections. ``grid``: the model's geometry, into
which every sequence is projected whatever its LiDAR (the intensity units stay the
sequence's: :func:`~mptf_ros.sensors.sensor_config.projection_sensor`); None projects a sequence
with its own sensor. The folder name holds a hash of everything that defines the inputs, so
a changed sensor, grid or BEV kind builds a new cache instead of reading a stale one.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np

from mptf_ros.datasets.base import Sequence
from mptf_ros.descriptors.projection import input_views
from mptf_ros.sensors.sensor_config import SensorConfig, projection_sensor

__all__ = ["InputCache", "CacheError", "CACHE_VERSION", "BEV_KINDS"]

CACHE_VERSION = 1
#: The BEV kinds a cache holds (``projection.input_views``, the views the node's descriptor makes).
BEV_KINDS = ("ndt", "standard")


class CacheError(RuntimeError):
    """A cache folder is missing, incomplete or does not match what was asked for."""


def _grid(seq: Sequence, grid: SensorConfig | None) -> SensorConfig:
    """The projection sensor of ``seq``'s frames: ``grid`` with the sequence's intensity units."""
    return seq.sensor if grid is None else projection_sensor(grid, seq.sensor)


def _key(seq: Sequence, bev: str, grid: SensorConfig | None = None) -> str:
    proj = _grid(seq, grid)
    fields = {
        "v": CACHE_VERSION,
        "name": seq.name,
        "source": seq.meta.get("folder", seq.meta.get("root", "")),
        "frames": len(seq),
        "sensor": proj.to_dict(),
        "bev": bev,
    }
    if proj != seq.sensor:  # projected into another grid (a sequence in its own keeps its old key)
        fields["input_sensor"] = seq.sensor.to_dict()
    blob = json.dumps(fields, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:10]


class InputCache:
    """The cached inputs of one :class:`Sequence` (read-only memmaps)."""

    def __init__(self, folder: Path) -> None:
        folder = Path(folder)
        meta_path = folder / "meta.json"
        if not meta_path.exists():
            raise CacheError(f"{folder} is not an input cache (no meta.json)")
        self.meta = json.loads(meta_path.read_text())
        if not self.meta.get("complete"):
            raise CacheError(f"{folder}: cache build did not finish; delete it and rebuild")
        self.folder = folder
        self.name: str = self.meta["name"]
        #: the grid the views were projected into
        self.sensor = SensorConfig.from_dict(self.meta["sensor"])
        #: the sequence's own sensor (the LiDAR that made the scans)
        self.input_sensor = SensorConfig.from_dict(self.meta.get("input_sensor", self.meta["sensor"]))
        self.bev_kind: str = self.meta["bev"]
        self.riv = np.load(folder / "riv.npy", mmap_mode="r")
        self.bev = np.load(folder / "bev.npy", mmap_mode="r")
        self.poses = np.load(folder / "poses.npy")
        self.stamps_s = np.load(folder / "stamps.npy")
        n = len(self.poses)
        if self.riv.shape[0] != n or self.bev.shape[0] != n:
            raise CacheError(f"{folder}: {self.riv.shape[0]} / {self.bev.shape[0]} inputs for {n} poses")

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @property
    def world(self) -> str:
        """Which coordinate frame the poses live in (sessions of one town share it)."""
        return str(self.meta.get("world", self.name))

    def inputs(self, idx: np.ndarray | list[int]) -> tuple[np.ndarray, np.ndarray]:
        """float32 ``(B, 2, H, W)`` and ``(B, 4, H, W)`` for frames ``idx``."""
        idx = np.asarray(idx, dtype=np.int64)
        return self.riv[idx].astype(np.float32), self.bev[idx].astype(np.float32)

    @classmethod
    def build(
        cls,
        seq: Sequence,
        folder: Path,
        bev: str = "ndt",
        world: str | None = None,
        progress: bool = True,
        grid: SensorConfig | None = None,
    ) -> InputCache:
        """Project every frame of ``seq`` into ``folder`` (into ``grid`` when given) and open the result."""
        if bev not in BEV_KINDS:
            raise ValueError(f"unknown BEV kind {bev!r}; choose one of {sorted(BEV_KINDS)}")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        s = _grid(seq, grid)
        n = len(seq)
        riv = np.lib.format.open_memmap(folder / "riv.npy", mode="w+", dtype=np.float16, shape=(n, 2, s.height, s.width))
        bevs = np.lib.format.open_memmap(folder / "bev.npy", mode="w+", dtype=np.float16, shape=(n, 4, s.height, s.width))
        frames = range(n)
        if progress:
            from tqdm import tqdm

            frames = tqdm(frames, desc=f"cache {seq.name}", unit="scan", leave=False)
        for i in frames:
            cloud = seq[i]
            r, b = input_views(cloud.xyz, cloud.intensity, s, bev=bev)
            riv[i] = r
            bevs[i] = b
        riv.flush()
        bevs.flush()
        del riv, bevs
        np.save(folder / "poses.npy", seq.poses)
        np.save(folder / "stamps.npy", seq.stamps_s)
        meta = {
            "version": CACHE_VERSION,
            "name": seq.name,
            "world": world or seq.meta.get("world") or seq.meta.get("root") or seq.name,
            "sensor": s.to_dict(),
            "input_sensor": seq.sensor.to_dict(),
            "bev": bev,
            "frames": n,
            "source": seq.meta.get("folder", seq.meta.get("root", "")),
            "complete": True,
        }
        (folder / "meta.json").write_text(json.dumps(meta, indent=2))
        return cls(folder)

    @classmethod
    def open_or_build(
        cls,
        seq: Sequence,
        cache_root: Path,
        bev: str = "ndt",
        world: str | None = None,
        progress: bool = True,
        wait_s: float = 0.0,
        grid: SensorConfig | None = None,
    ) -> InputCache:
        """The cache of ``seq`` under ``cache_root`` (projected into ``grid`` when given), built
        on first use. ``wait_s`` > 0 waits up to that long for another process (rank 0 of a DDP
        run) to build it instead."""
        import time

        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", seq.name).strip("_") or "seq"
        folder = Path(cache_root) / f"{safe}-{_key(seq, bev, grid)}"
        deadline = time.monotonic() + wait_s
        while True:
            try:
                return cls(folder)
            except (CacheError, OSError, ValueError):
                if time.monotonic() >= deadline:
                    break
                time.sleep(2.0)
        if wait_s > 0:
            raise CacheError(f"{folder}: not built by another process within {wait_s:.0f} s")
        return cls.build(seq, folder, bev=bev, world=world, progress=progress, grid=grid)
