"""Map metrics: Chamfer distance of occupied cells, grid-map PSNR, explored area (NumPy).

* ``chamfer``: the occupied cells' centres of two maps as 2-D point clouds; the mean distance
  (metres, not squared) from each point of one to the nearest of the other, summed over the
  two directions. Infinite when one map has no occupied cell.
* ``psnr``: both maps as images with 1 = occupied, 0 = free, 0.5 = unknown (the truth has no
  unknown cells), ``10 log10(1 / MSE)`` over the cells of ``mask`` (the building's footprint).
* ``explored_area``: the known-free cells' area (m²).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pcal_jax.tasks.mapping.grid import GridSpec

__all__ = ["occupied_points", "chamfer", "psnr", "explored_area"]


def occupied_points(occupied: np.ndarray, spec: GridSpec) -> np.ndarray:
    """Centres (N, 2) of the True cells of a (nx, ny) bool map."""
    occupied = np.asarray(occupied, bool)
    if occupied.shape != spec.shape:
        raise ValueError(f"occupied_points: map shape {occupied.shape} is not the grid's {spec.shape}")
    return spec.centres()[occupied]


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance (m) of point sets a (N, 2), b (M, 2): mean NN distance a→b + b→a."""
    a, b = np.asarray(a, np.float64).reshape(-1, 2), np.asarray(b, np.float64).reshape(-1, 2)
    if len(a) == 0 or len(b) == 0:
        return float("inf")
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def psnr(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB, peak 1) of an estimated map image against a true one, both (nx, ny) in [0, 1]."""
    estimate, truth = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if estimate.shape != truth.shape:
        raise ValueError(f"psnr: estimate {estimate.shape} and truth {truth.shape} differ in shape")
    mask = np.ones(truth.shape, bool) if mask is None else np.asarray(mask, bool)
    if mask.shape != truth.shape or not mask.any():
        raise ValueError(f"psnr: mask must be a non-empty {truth.shape} bool map")
    mse = float(np.mean((estimate[mask] - truth[mask]) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))


def explored_area(image: np.ndarray, spec: GridSpec) -> float:
    """Area (m²) of the known-free cells (value 0) of a map image (nx, ny)."""
    return float(np.count_nonzero(np.asarray(image) == 0.0) * spec.cell_area)
