"""The pieces a procedural town's triangles come in, shared by the town and the modules that
build it (kept apart from town.py so those modules can import them without a cycle)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CURB_HEIGHT", "LANES_PER_DIR", "Road", "_Part", "_Removable"]

CURB_HEIGHT = 0.15
LANES_PER_DIR = 2


@dataclass
class _Part:
    tris: np.ndarray
    mat: np.ndarray
    obj: np.ndarray


@dataclass
class _Removable:
    part: _Part
    removed_from: int  # first session without it


@dataclass(frozen=True)
class Road:
    """One straight street: ``axis`` 'x' (runs north-south at x = ``coord``) or 'y'."""

    axis: str
    coord: float
    lane_width: float
    parking: bool
    sidewalk: float
    lanes: int = LANES_PER_DIR

    @property
    def half_carriage(self) -> float:
        """Centre line to curb (lanes plus parking lane or gutter)."""
        return self.lanes * self.lane_width + (2.2 if self.parking else 0.4)

    @property
    def half_corridor(self) -> float:
        """Centre line to the back of the sidewalk."""
        return self.half_carriage + self.sidewalk
