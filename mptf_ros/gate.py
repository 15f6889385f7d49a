"""The cloud gate: which clouds can describe a place at all.

A cloud is described, inserted and queried only when it passes both checks:

- ``min_points`` points with a range the projections use (``[min_range, max_range)`` of the
  sensor preset): a cloud whose returns all lie at the origin, on the ego vehicle or beyond
  the range is *sparse*, however many points it carries;
- enough spatial structure: its kept points must reach ``min_extent`` metres from the sensor
  (the 90th percentile of their horizontal range, robust to a few stray returns) and occupy
  ``min_occupied_cells`` cells of 1 m x 1 m seen from above. A blocked or covered LiDAR, or
  one in dense fog, returns thousands of points within a metre or two: a *degenerate* cloud.
  Its descriptor would look like every other degenerate cloud's, so it is skipped: never
  inserted, never queried.

The defaults let every real scan in ``../shared/data`` and every synthetic scan through (the
smallest extent there is about 11 m and the fewest cells about 2,200: ``test/test_gate.py``);
a LiDAR covered up to 1.5 m gives an extent of 1.5 m and a few dozen cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mptf_ros.sensors.pointcloud import Cloud

__all__ = ["CloudGate", "GateResult", "SPARSE", "DEGENERATE"]

SPARSE = "sparse"
DEGENERATE = "degenerate"
CELL_SIZE_M = 1.0  # the grid below assumes 1 m: cell = floor(x) + offset


@dataclass(frozen=True)
class GateResult:
    """What the gate saw: ``reason`` is ``None`` (the cloud passes), ``sparse`` or ``degenerate``."""

    reason: str | None
    valid_points: int
    extent_m: float  # the 90th percentile of the horizontal range; NaN when not needed
    occupied_cells: int

    @property
    def passed(self) -> bool:
        return self.reason is None

    def describe(self, gate: CloudGate) -> str:
        """One line for a log: why the cloud was skipped."""
        if self.reason == SPARSE:
            return f"{self.valid_points} points within [{gate.min_range:g}, {gate.max_range:g}) m < min_points {gate.min_points}"
        if self.reason == DEGENERATE:
            return (f"degenerate cloud: extent {self.extent_m:.1f} m (min_extent {gate.min_extent:g}), "
                    f"{self.occupied_cells} occupied 1 m cells (min_occupied_cells {gate.min_occupied_cells})")
        return "passes"


class CloudGate:
    """Counts a cloud's usable points and measures its structure (see the module docstring)."""

    def __init__(self, min_points: int = 1000, min_extent: float = 5.0, min_occupied_cells: int = 200,
                 min_range: float = 1.0, max_range: float = 80.0) -> None:
        if min_points < 0 or min_occupied_cells < 0:
            raise ValueError(f"need min_points >= 0 and min_occupied_cells >= 0, got {min_points}, {min_occupied_cells}")
        if not (math.isfinite(min_extent) and min_extent >= 0):
            raise ValueError(f"min_extent must be a finite number >= 0, got {min_extent}")
        if not 0.0 <= min_range < max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {min_range}, {max_range}")
        self.min_points = int(min_points)
        self.min_extent = float(min_extent)
        self.min_occupied_cells = int(min_occupied_cells)
        self.min_range = float(min_range)
        self.max_range = float(max_range)

    def check(self, cloud: Cloud) -> GateResult:
        """Measure ``cloud`` and say whether it passes (a few passes over the points: the node
        runs this on every cloud)."""
        xyz = cloud.xyz
        x, y = xyz[:, 0], xyz[:, 1]
        rho2 = x * x
        rho2 += y * y
        r2 = xyz[:, 2] * xyz[:, 2]
        r2 += rho2
        keep = (r2 >= np.float32(self.min_range) ** 2) & (r2 < np.float32(self.max_range) ** 2)
        valid = int(np.count_nonzero(keep))
        if valid < max(self.min_points, 1):
            return GateResult(SPARSE, valid, 0.0, 0)
        # extent >= min_extent <=> at least a tenth of the kept points lie that far out
        far = int(np.count_nonzero(keep & (rho2 >= np.float32(self.min_extent) ** 2)))
        half = int(math.ceil(self.max_range / CELL_SIZE_M))
        side = 2 * half + 1
        # kept points lie within max_range, so x + half and y + half are positive: truncation
        # floors them; the others go to a spare cell
        cell = np.add(x, np.float32(half), dtype=np.float32).astype(np.intp)
        cell *= side
        cell += np.add(y, np.float32(half), dtype=np.float32).astype(np.intp)
        np.putmask(cell, ~keep, side * side)
        occupied = int(np.count_nonzero(np.bincount(cell, minlength=side * side + 1)[: side * side]))
        if 10 * far >= valid and occupied >= self.min_occupied_cells:
            return GateResult(None, valid, float("nan"), occupied)
        extent = float(np.sqrt(np.percentile(rho2[keep], 90)))
        return GateResult(DEGENERATE, valid, extent, occupied)
