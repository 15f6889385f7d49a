"""Training MPTF-Net: input caches, positive / negative mining, the triplet loss and the loop.

``torch`` is imported inside the functions that need it.
"""

from __future__ import annotations

from mptf_ros.training.cache import CacheError, InputCache
from mptf_ros.training.mining import Batch, FramePool, MiningConfig, overlap_positive_lists, range_overlap
from mptf_ros.training.trainer import TrainConfig, Trainer, TrainingError, build_pool

__all__ = [
    "InputCache",
    "CacheError",
    "MiningConfig",
    "FramePool",
    "Batch",
    "range_overlap",
    "overlap_positive_lists",
    "TrainConfig",
    "Trainer",
    "TrainingError",
    "build_pool",
]
