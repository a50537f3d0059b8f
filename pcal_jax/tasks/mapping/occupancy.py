"""Occupancy mapping from depth panoramas: log-odds updates, fused over a trajectory (pure JAX).

A camera at planar pose ``(x, y, yaw)`` stands ``camera_height`` above the floor (z = 0),
upright; its frame is the project's (DESIGN.md §2: centre column along +y, z up) turned by
``yaw`` about z, so it looks along ``(−sin yaw, cos yaw)`` in the world. Pixel ray ``d`` of a
depth panorama (range, metres; 0 = no depth) reaches the world point
``(x, y, camera_height) + R_z(yaw) d · depth``.

The map is a column of ``height_bins`` equal slices of the obstacle band
``[obstacle_low, obstacle_high]`` over each cell of a :class:`GridSpec` (a 2.5-D grid, as
OctoMap-style maps are projected to 2-D): a cell is an obstacle when *any* slice is occupied,
so rays passing under a table top or between a shelf's boards do not erase the table or the
shelf. Per step and per slice:

* **hit**: the ray's end point lies in the cell and the slice (inside the band) and its range
  is within ``max_range``;
* **free**: a point sampled along the ray every ``ray_step`` metres *before* its end (and
  within ``max_range``) lies in the cell and the slice (points below the band, down to the
  floor, count for the lowest slice; points above it for none).

A slice with a hit this step gets ``hit_logodds`` (a hit outweighs the rays that pass in
front of the surface within the same cell), else a slice with a free sample gets
``free_logodds``; log-odds add up over steps, clamped to ``[−clamp, clamp]``. A cell is
*occupied* when some slice's log-odds are > 0, else *free* when its lowest slice's are < 0 (a
ray reached the floor level there: above a cabinet taller than the camera only the top slice
is ever seen, and that says nothing about the cabinet below), else *unknown*; ``observed``
records which cells ever got any evidence. ``update`` is one jit-compiled step; ``fuse`` scans a whole
trajectory, ``(T, H, W)`` depths with ``(T, 3)`` poses, in one compiled loop.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import sphere, validate
from pcal_jax.tasks.mapping.grid import GridSpec

Array = jax.Array

__all__ = ["MapperConfig", "MapState", "empty_map", "world_points", "step_evidence", "update_map", "update",
           "fuse", "tri_state"]


@dataclasses.dataclass(frozen=True)
class MapperConfig:
    """The mapper's geometry and evidence weights (metres; log-odds units).

    camera_height: the camera above the floor. obstacle_low / obstacle_high: the obstacle
    band above the floor (a ground robot's body; the floor and a door's lintel lie outside).
    height_bins: slices of the band per cell (1 = a plain 2-D grid).
    max_range: depth beyond this is ignored (hits) and rays are carved only this far.
    ray_step: spacing of the free-space samples along a ray (≤ half a cell keeps every cell a
    ray crosses). hit_logodds > 0, free_logodds < 0: one step's evidence; clamp: |log-odds| cap.
    """

    camera_height: float = 1.2
    obstacle_low: float = 0.25
    obstacle_high: float = 1.5
    height_bins: int = 25  # 5 cm slices: a table top (4 cm) and the rays just under it fall in different slices
    max_range: float = 8.0
    ray_step: float = 0.05
    hit_logodds: float = 0.85
    free_logodds: float = -0.4
    clamp: float = 6.0

    def __post_init__(self):
        if not 0.0 <= self.obstacle_low < self.obstacle_high:
            raise ValueError(f"MapperConfig needs 0 <= obstacle_low < obstacle_high, got "
                             f"{self.obstacle_low}, {self.obstacle_high}")
        for name in ("camera_height", "max_range", "ray_step", "hit_logodds", "clamp"):
            validate.number(f"MapperConfig.{name}", getattr(self, name), positive=True)
        validate.number("MapperConfig.height_bins", self.height_bins, integer=True, positive=True)
        validate.number("MapperConfig.free_logodds", self.free_logodds, high=0, high_open=True)

    @property
    def num_samples(self) -> int:
        """Free-space samples per ray: ``ceil(max_range / ray_step)``."""
        return int(math.ceil(self.max_range / self.ray_step))


class MapState(NamedTuple):
    """logodds (nx, ny, height_bins) float32; observed (nx, ny) bool: the cell ever got evidence."""

    logodds: Array
    observed: Array


def empty_map(spec: GridSpec, config: MapperConfig = MapperConfig()) -> MapState:
    """A map with no evidence on ``spec`` (``config.height_bins`` slices per cell)."""
    return MapState(jnp.zeros(spec.shape + (config.height_bins,), jnp.float32), jnp.zeros(spec.shape, bool))


def _world_rays(height: int, width: int, yaw: Array) -> Array:
    """Unit pixel rays (H, W, 3) of an upright camera turned by ``yaw`` about z, in the world."""
    rays = sphere.pixel_rays(height, width)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x = c * rays[..., 0] - s * rays[..., 1]
    y = s * rays[..., 0] + c * rays[..., 1]
    return jnp.stack([x, y, rays[..., 2]], axis=-1)


def world_points(depth: Array, pose: Array, camera_height: float) -> Array:
    """World points (H, W, 3) of a depth panorama (H, W) seen from ``pose`` (3,) = (x, y, yaw)."""
    rays = _world_rays(depth.shape[0], depth.shape[1], pose[2])
    centre = jnp.stack([pose[0], pose[1], jnp.asarray(camera_height, depth.dtype)])
    return centre + rays * depth[..., None]


def _flat_cells(xy: Array, spec: GridSpec) -> Array:
    """Flat cell index (...,) of points (..., 2); ``nx·ny`` (out of range: dropped) outside the grid."""
    ij = jnp.floor((xy - jnp.asarray(spec.origin, xy.dtype)) / spec.cell).astype(jnp.int32)
    nx, ny = spec.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
    return jnp.where(inside, ij[..., 0] * ny + ij[..., 1], nx * ny)


def _slice(z: Array, config: MapperConfig) -> Array:
    """Slice index (...,) int32 of heights (...,): below the band -> 0, above -> the last."""
    width = (config.obstacle_high - config.obstacle_low) / config.height_bins
    return jnp.clip(jnp.floor((z - config.obstacle_low) / width), 0, config.height_bins - 1).astype(jnp.int32)


def _count(flat: Array, valid: Array, size: int) -> Array:
    """How many valid entries fall in each of ``size`` cells -> (size,) float32."""
    index = jnp.where(valid, flat, size).reshape(-1)
    return jnp.zeros(size, jnp.float32).at[index].add(1.0, mode="drop")


def step_evidence(depth: Array, pose: Array, spec: GridSpec, config: MapperConfig) -> Array:
    """One panorama's log-odds evidence (nx, ny, height_bins): ``hit_logodds`` / ``free_logodds`` / 0.

    Args:
      depth: (H, W) range in metres, 0 = no depth. pose: (3,) ``(x, y, yaw)``.
    """
    if depth.ndim != 2:
        raise ValueError(f"step_evidence expects one depth panorama (H, W), got shape {depth.shape}")
    depth = depth.astype(jnp.float32)
    pose = jnp.asarray(pose, jnp.float32)
    bins = config.height_bins
    size = spec.shape[0] * spec.shape[1] * bins
    rays = _world_rays(depth.shape[0], depth.shape[1], pose[2])  # (H, W, 3)
    centre = jnp.stack([pose[0], pose[1], jnp.float32(config.camera_height)])
    valid = (depth > 0) & jnp.isfinite(depth)
    ends = centre + rays * depth[..., None]
    hit = valid & (depth <= config.max_range) & (ends[..., 2] >= config.obstacle_low) & \
        (ends[..., 2] <= config.obstacle_high)
    hits = _count(_flat_cells(ends[..., :2], spec) * bins + _slice(ends[..., 2], config), hit, size)

    r = (jnp.arange(config.num_samples, dtype=jnp.float32) + 0.5) * config.ray_step  # (K,)
    samples = centre + rays[..., None, :] * r[:, None]  # (H, W, K, 3)
    before = valid[..., None] & (r < depth[..., None]) & (r <= config.max_range)
    in_band = (samples[..., 2] >= 0.0) & (samples[..., 2] <= config.obstacle_high)
    frees = _count(_flat_cells(samples[..., :2], spec) * bins + _slice(samples[..., 2], config), before & in_band, size)
    evidence = jnp.where(hits > 0, config.hit_logodds, jnp.where(frees > 0, config.free_logodds, 0.0))
    return evidence.reshape(spec.shape + (bins,))


def update_map(state: MapState, depth: Array, pose: Array, spec: GridSpec, config: MapperConfig) -> MapState:
    """``state`` with one panorama's evidence added (clamped); unbatched, not compiled."""
    evidence = step_evidence(depth, pose, spec, config)
    logodds = jnp.clip(state.logodds + evidence, -config.clamp, config.clamp)
    return MapState(logodds, state.observed | jnp.any(evidence != 0, axis=-1))


update = jax.jit(update_map, static_argnames=("spec", "config"))
update.__doc__ = "jit-compiled :func:`update_map` (one trace per spec, config and depth shape)."


@functools.partial(jax.jit, static_argnames=("spec", "config"))
def fuse(depths: Array, poses: Array, spec: GridSpec, config: MapperConfig, initial: MapState | None = None) -> MapState:
    """The map of a whole trajectory: depths (T, H, W), poses (T, 3) -> :class:`MapState`,
    one compiled ``lax.scan`` over the steps (from ``initial``, default empty)."""
    if depths.ndim != 3 or poses.shape != (depths.shape[0], 3):
        raise ValueError(f"fuse expects depths (T, H, W) and poses (T, 3), got {depths.shape} and {poses.shape}")
    state = empty_map(spec, config) if initial is None else initial

    def body(state, step):
        return update_map(state, step[0], step[1], spec, config), None

    state, _ = jax.lax.scan(body, state, (depths, poses))
    return state


def tri_state(state: MapState) -> np.ndarray:
    """The map as an image (nx, ny) float32: 1 occupied (some slice > 0), 0 free (none > 0 and
    the lowest slice < 0), 0.5 unknown."""
    logodds = np.asarray(state.logodds)
    occupied, free = logodds.max(axis=-1) > 0, logodds[..., 0] < 0
    return np.where(occupied, 1.0, np.where(free, 0.0, 0.5)).astype(np.float32)
