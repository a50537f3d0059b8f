"""Map-free visual localization with calibrated panoramic depth (paper §4.2, A.3, Table B.3).

A query panorama is localized against a map made of ONE reference panorama and its depth:
``build_map`` synthesizes the reference at N_t translations × N_r yaws (one jit call,
``synthesis``), ``localize`` retrieves candidate views by a global descriptor, matches local
features with them, lifts the matches to 3-D with the synthesized depth and solves the pose
with panoramic PnP-RANSAC.

Offline stand-ins for the paper's learned parts (their weights cannot be downloaded here):
NetVLAD -> a global descriptor correlated over every yaw shift with an FFT (``retrieval``): a
grey thumbnail, or the depth network's own bottleneck features (``LocalizationConfig.retrieval``);
SuperPoint -> OpenCV SIFT on the equirectangular image (``matching``). The pose comes from
pycolmap's EQUIRECTANGULAR camera (``pose``). OpenCV and pycolmap are the optional extra
``localization`` (``pip install -e ".[localization]"``): importing this package works
without them; the functions that need them raise an ImportError naming the extra.
"""

from pcal_jax.tasks.localization.frames import pose_from_colmap, pose_to_colmap
from pcal_jax.tasks.localization.pipeline import (Localization, LocalizationConfig, Map, build_map, localize,
                                                  pose_errors, retrieve)
from pcal_jax.tasks.localization.pose import PoseResult, estimate_pose
from pcal_jax.tasks.localization.synthesis import grid_poses, resize_panorama, synthesize_views

__all__ = ["LocalizationConfig", "Map", "Localization", "PoseResult", "build_map", "retrieve", "localize", "pose_errors",
           "estimate_pose", "grid_poses", "synthesize_views", "resize_panorama", "pose_to_colmap",
           "pose_from_colmap"]
