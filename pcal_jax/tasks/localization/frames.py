"""Conversions between this project's camera frame and COLMAP's (DESIGN.md §2 and §9).

Ours: right-handed, x right, y forward, z up; a pose (R, t) puts a camera at t with
orientation R (its axes are R's columns), so a world point p is ``Rᵀ (p − t)`` in the camera.
COLMAP: x right, y down, z forward; a pose is ``cam_from_world`` (Rc, tc): ``x = Rc X + tc``.
The change of axes is ``colmap = M @ ours`` with ``M = [[1,0,0],[0,0,−1],[0,1,0]]``.
COLMAP puts pixel centres at +0.5 (the first pixel's centre is 0.5), we at integers.

Plain NumPy, float64: these run on pycolmap's inputs and outputs, outside jit.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = ["COLMAP_FROM_OURS", "points_to_colmap", "pixels_to_colmap", "pose_to_colmap", "pose_from_colmap"]

COLMAP_FROM_OURS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _as_float(name: str, x, last: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 1 or x.shape[-1] != last:
        raise ValueError(f"{name} must be (..., {last}), got shape {x.shape}")
    return x


def points_to_colmap(points) -> np.ndarray:
    """World points (..., 3) in our axes -> the same points in COLMAP's axes (..., 3)."""
    return _as_float("points", points, 3) @ COLMAP_FROM_OURS.T


def pixels_to_colmap(xy) -> np.ndarray:
    """Our pixel coordinates (..., 2) (centres on integers) -> COLMAP's (centres at +0.5)."""
    return _as_float("xy", xy, 2) + 0.5


def _check_pose(rotation, translation) -> Tuple[np.ndarray, np.ndarray]:
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    if rotation.shape != (3, 3) or translation.shape != (3,):
        raise ValueError(f"pose must be rotation (3, 3) and translation (3,), got {rotation.shape} and {translation.shape}")
    return rotation, translation


def pose_to_colmap(rotation, translation) -> Tuple[np.ndarray, np.ndarray]:
    """Our camera pose (R (3, 3), t (3,)) -> COLMAP's ``cam_from_world`` (Rc (3, 3), tc (3,)).

    For world points given to COLMAP as ``points_to_colmap(p)``: ``Rc = M Rᵀ Mᵀ``,
    ``tc = −M Rᵀ t``, so that ``Rc (M p) + tc = M Rᵀ (p − t)``.
    """
    rotation, translation = _check_pose(rotation, translation)
    m = COLMAP_FROM_OURS
    return m @ rotation.T @ m.T, -m @ rotation.T @ translation


def pose_from_colmap(rotation, translation) -> Tuple[np.ndarray, np.ndarray]:
    """COLMAP's ``cam_from_world`` (Rc (3, 3), tc (3,)) -> our camera pose (R (3, 3), t (3,)).

    The inverse of :func:`pose_to_colmap`: ``R = Mᵀ Rcᵀ M`` (our world-to-camera rotation is
    ``Mᵀ Rc M``) and the camera centre ``t = Mᵀ (−Rcᵀ tc)``.
    """
    rotation, translation = _check_pose(rotation, translation)
    m = COLMAP_FROM_OURS
    return m.T @ rotation.T @ m, m.T @ (-rotation.T @ translation)
