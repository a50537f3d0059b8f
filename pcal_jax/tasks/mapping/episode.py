"""One recorded episode on a floor plan: the tour, its panoramas and depth, noisy odometry.

``record_episode(plan, steps=..., ...)`` plans the tour (``agent.tour_path``), drives it
(``agent.follow``: true poses, actions, collisions against the mesh), adds odometry noise and
ray-casts an RGB + range panorama at every true pose (``pcal_jax.data.render``; the camera
``camera_height`` above the floor, turned by the pose's yaw). The panoramas are what a method
sees; the odometry poses are what its mapper gets.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pcal_jax.data.floorplan import Floorplan
from pcal_jax.data.render import render_panorama
from pcal_jax.tasks.mapping.agent import AgentConfig, CollisionChecker, Trajectory, follow, odometry_poses, tour_path

__all__ = ["Episode", "record_episode", "yaw_rotation"]


class Episode(NamedTuple):
    """trajectory: :class:`Trajectory` (T poses); images (T, H, W, 3) uint8 (8-bit, as the
    benchmark's splits store them); depths (T, H, W) float32 true range (0 = no hit)."""

    trajectory: Trajectory
    images: np.ndarray
    depths: np.ndarray


def yaw_rotation(yaw: float) -> np.ndarray:
    """(3, 3) rotation about z by ``yaw`` (the camera-to-world rotation of an upright pose)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def record_episode(plan: Floorplan, *, steps: int, height: int, width: int, camera_height: float,
                   agent: AgentConfig = AgentConfig(), supersample: int = 1, odometry_seed: int = 0,
                   progress=None) -> Episode:
    """Drive the scripted tour of ``plan`` for ``steps`` poses and render every one.

    ``progress``: optional callable ``progress(done, total)`` after each panorama.
    """
    if camera_height >= plan.scene.ceiling:
        raise ValueError(f"record_episode camera_height {camera_height} is not below the ceiling {plan.scene.ceiling}")
    checker = CollisionChecker(plan.scene.mesh, agent)
    track = follow(tour_path(plan.rooms, plan.door_rooms, checker), 0.0, checker, steps)
    track = track._replace(odometry=odometry_poses(track.poses, track.actions, agent, seed=odometry_seed))
    images = np.zeros((steps, height, width, 3), np.uint8)
    depths = np.zeros((steps, height, width), np.float32)
    for t, (x, y, yaw) in enumerate(track.poses):
        rgb, depth = render_panorama(plan.scene, np.array([x, y, camera_height]), height=height, width=width,
                                     rotation=yaw_rotation(yaw), supersample=supersample)
        images[t] = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
        depths[t] = depth
        if progress is not None:
            progress(t + 1, steps)
    return Episode(track, images, depths)
