"""The pieces a procedural town's triangles come in, shared by the town and the modules that
build it (kept apart from town.py so those modules can import them without a cycle)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CURB_HEIGHT", "_Part", "_Removable"]

CURB_HEIGHT = 0.15


@dataclass
class _Part:
    tris: np.ndarray
    mat: np.ndarray
    obj: np.ndarray


@dataclass
class _Removable:
    part: _Part
    removed_from: int  # first session without it
