"""Panoramic absolute pose: PnP-RANSAC on the whole sphere with pycolmap (the ``localization`` extra).

COLMAP's ``EQUIRECTANGULAR`` camera model with ``estimate_and_refine_absolute_pose`` (LO-RANSAC,
then non-linear refinement) handles bearings in every direction, behind the camera included.
Pitfalls measured with pycolmap 4.2.1 (DESIGN.md §9): a camera needs ``params=[W, H]`` and
``Camera.summary()`` crashes for this model, so neither is left to chance here.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from pcal_jax.tasks.localization import frames

__all__ = ["PoseResult", "require_pycolmap", "estimate_pose"]


class PoseResult(NamedTuple):
    """A localization's outcome. ``success`` False: no pose (rotation/translation None) and a
    ``reason``. rotation (3, 3), translation (3,): the query camera in the map (reference) frame,
    DESIGN.md §2. num_matches: correspondences given; num_inliers: RANSAC's inliers;
    inlier_mask: (num_matches,) bool where RANSAC ran, else None."""

    success: bool
    rotation: Optional[np.ndarray]
    translation: Optional[np.ndarray]
    num_matches: int
    num_inliers: int
    reason: str = ""
    inlier_mask: Optional[np.ndarray] = None


def require_pycolmap():
    """The ``pycolmap`` module, or an ImportError naming the extra that installs it."""
    try:
        import pycolmap  # lazy: optional extra (localization)
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError('panoramic pose estimation needs pycolmap: pip install -e ".[localization]"') from error
    return pycolmap


def failure(reason: str, num_matches: int = 0, num_inliers: int = 0, inlier_mask=None) -> PoseResult:
    """A PoseResult without a pose."""
    return PoseResult(False, None, None, int(num_matches), int(num_inliers), reason, inlier_mask)


def estimate_pose(xy: np.ndarray, points: np.ndarray, height: int, width: int, *, max_error: float = 4.0,
                  min_inliers: int = 20, min_inlier_ratio: float = 0.05, seed: int = 0) -> PoseResult:
    """Pose of a panorama from 2-D–3-D correspondences.

    Args:
      xy: (M, 2) pixel coordinates in the query panorama (our convention: centres on integers).
      points: (M, 3) the matched points in the map (reference camera) frame, metres.
      height, width: the query panorama's size.
      max_error: RANSAC inlier threshold in pixels of the panorama.
      min_inliers: fewer RANSAC inliers than this is a failure ("too few inliers").
      min_inlier_ratio: RANSAC's own minimum inlier ratio.
      seed: RANSAC's random seed (deterministic results).

    Returns:
      A :class:`PoseResult`; failures (too few matches or inliers, RANSAC found nothing)
      carry a reason instead of a pose.
    """
    xy = np.asarray(xy, np.float64)
    points = np.asarray(points, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or points.shape != (len(xy), 3):
        raise ValueError(f"estimate_pose: xy must be (M, 2) and points (M, 3), got {xy.shape} and {points.shape}")
    if len(xy) < max(min_inliers, 4):
        return failure(f"too few matches ({len(xy)} < {max(min_inliers, 4)})", len(xy))
    pycolmap = require_pycolmap()
    camera = pycolmap.Camera(model="EQUIRECTANGULAR", width=int(width), height=int(height),
                             params=[float(width), float(height)])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(max_error)
    options.ransac.min_inlier_ratio = float(min_inlier_ratio)
    options.ransac.random_seed = int(seed)
    options.ransac.num_threads = 1
    answer = pycolmap.estimate_and_refine_absolute_pose(frames.pixels_to_colmap(xy), frames.points_to_colmap(points),
                                                        camera, options)
    if answer is None:
        return failure("RANSAC found no pose", len(xy))
    inliers = int(answer["num_inliers"])
    mask = np.asarray(answer["inlier_mask"], bool)
    if inliers < min_inliers:
        return failure(f"too few inliers ({inliers} < {min_inliers})", len(xy), inliers, mask)
    cam_from_world = answer["cam_from_world"]
    rotation, translation = frames.pose_from_colmap(cam_from_world.rotation.matrix(), cam_from_world.translation)
    return PoseResult(True, rotation, translation, len(xy), inliers, "", mask)
