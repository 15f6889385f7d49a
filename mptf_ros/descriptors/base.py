"""The descriptor interface: a cloud in, a database vector and a compact yaw signature out.

The ``descriptor`` setting names one of two implementations (:mod:`.mptf`, :mod:`.scan_context`)
of one small interface, so the recognizer, the evaluation and the benchmarks never care which
one runs:

- ``project(cloud)`` builds its inputs (the two MPTF views, or the Scan Context grid);
  ``embed(inputs)`` turns them into ``(vector float32 (dim,), signature uint8 (n,))``;
  ``describe(cloud)`` is both.
- ``rerank(vector, signature, matches)`` scores the database matches exactly and gives each a
  yaw: ``[(match, distance, yaw)]`` best first.
- ``describe_many(clouds)`` and ``distances(query, database, allowed)``: the same vectors and
  the same ranking for a whole evaluation split (``mptf evaluate``), so what is measured is
  what the node runs; ``exhaustive=True`` is Scan Context's paper protocol (every database
  entry compared exactly, no ring-key prefilter).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any, Protocol

import numpy as np

from mptf_ros.sensors.pointcloud import Cloud
from mptf_ros.sensors.sensor_config import SensorConfig

__all__ = ["Descriptor", "DescriptorError", "stack_pairs", "squared_l2"]


class DescriptorError(ValueError):
    """A descriptor cannot be built (missing or broken model file, unknown name)."""


class Descriptor(Protocol):
    name: str
    dim: int
    default_distance_threshold: float
    model_sha256: str
    sensor: SensorConfig

    def project(self, cloud: Cloud) -> Any: ...

    def embed(self, inputs: Any) -> tuple[np.ndarray, np.ndarray]: ...

    def describe(self, cloud: Cloud) -> tuple[np.ndarray, np.ndarray]: ...

    def search_k(self, top_k: int) -> int: ...

    def rerank(self, vector: np.ndarray, signature: np.ndarray, matches: Sequence[Any]) -> list[tuple[Any, float, float]]: ...

    def describe_many(self, clouds: Iterable[Cloud]) -> tuple[np.ndarray, np.ndarray]: ...

    def distances(self, query: tuple[np.ndarray, np.ndarray], database: tuple[np.ndarray, np.ndarray],
                  allowed: np.ndarray | None = None, exhaustive: bool = False, fetch: int = 25) -> np.ndarray: ...


def stack_pairs(pairs: list[tuple[np.ndarray, np.ndarray]], dim: int) -> tuple[np.ndarray, np.ndarray]:
    if not pairs:
        return np.zeros((0, dim), np.float32), np.zeros((0, 0), np.uint8)
    return np.stack([d for d, _ in pairs]).astype(np.float32), np.stack([s for _, s in pairs])


def squared_l2(q: np.ndarray, db: np.ndarray) -> np.ndarray:
    """``(Q, D)`` squared L2 distances between the rows of ``q`` and ``db`` (float64)."""
    q = np.asarray(q, dtype=np.float64)
    db = np.asarray(db, dtype=np.float64)
    return (q * q).sum(1)[:, None] + (db * db).sum(1)[None, :] - 2.0 * q @ db.T
