"""The 2-D grid every map of the navigation task lives on (world frame, metres, z up).

Cell ``(i, j)`` of a :class:`GridSpec` covers ``[x0 + i c, x0 + (i + 1) c) × [y0 + j c,
y0 + (j + 1) c)`` and its centre is ``(x0 + (i + ½) c, y0 + (j + ½) c)``; maps are arrays
``(nx, ny)`` indexed ``[i, j]`` (x first). Rasterising a floor plan samples it at the cell
centres; a point falls in the cell ``floor((p − origin) / c)``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Tuple

import numpy as np

__all__ = ["GridSpec", "grid_for_bounds"]


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """origin: (x0, y0) of the grid's lower-left corner; cell: side (m); shape: (nx, ny)."""

    origin: Tuple[float, float]
    cell: float
    shape: Tuple[int, int]

    def __post_init__(self):
        if not (isinstance(self.cell, (int, float)) and self.cell > 0 and math.isfinite(self.cell)):
            raise ValueError(f"GridSpec.cell must be a positive number of metres, got {self.cell!r}")
        if len(self.shape) != 2 or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in self.shape):
            raise ValueError(f"GridSpec.shape must be two positive ints (nx, ny), got {self.shape!r}")
        if len(self.origin) != 2 or not all(math.isfinite(float(v)) for v in self.origin):
            raise ValueError(f"GridSpec.origin must be two finite numbers, got {self.origin!r}")

    @property
    def cell_area(self) -> float:
        return float(self.cell) ** 2

    def centres(self) -> np.ndarray:
        """Cell centres (nx, ny, 2) float64."""
        x = self.origin[0] + (np.arange(self.shape[0]) + 0.5) * self.cell
        y = self.origin[1] + (np.arange(self.shape[1]) + 0.5) * self.cell
        return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Integer cells (..., 2) of points (..., 2) (may lie outside the grid)."""
        return np.floor((np.asarray(xy, np.float64) - np.asarray(self.origin)) / self.cell).astype(np.int64)


def grid_for_bounds(lo, hi, cell: float, *, margin: float = 0.5) -> GridSpec:
    """The grid of ``cell`` covering the box [lo, hi] (2,) plus ``margin`` on every side,
    its origin on a multiple of ``cell`` (so two grids of one cell size over one scene align)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (2,) or hi.shape != (2,) or np.any(hi <= lo):
        raise ValueError(f"grid_for_bounds needs lo < hi, two (2,) points, got {lo} and {hi}")
    start = np.floor((lo - margin) / cell) * cell
    stop = np.ceil((hi + margin) / cell) * cell
    shape = tuple(int(n) for n in np.round((stop - start) / cell))
    return GridSpec((float(start[0]), float(start[1])), float(cell), shape)
