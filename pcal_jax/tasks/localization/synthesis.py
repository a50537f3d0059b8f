"""The map of map-free localization: synthetic panoramas of one RGB-D reference (paper §A.3).

The reference panorama and its (predicted) range map are forward-splatted (``warp``) to
N_t translations × N_r yaw rotations around the reference camera (gravity known: no pitch
or roll). All views of a map come out of one jit call, batched over the poses.

Poses follow DESIGN.md §2: view k sits at ``translations[k]`` in the reference camera frame
with orientation ``rotations[k]``.
"""

from __future__ import annotations

import functools
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import sphere, warp

Array = jax.Array

__all__ = ["grid_poses", "synthesize_views", "resize_panorama", "area_downsample"]


def grid_poses(extent: float, num_per_axis: int, num_yaws: int, *, height: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """The map's poses: a square xy grid × evenly spaced yaws, translation-major.

    Args:
      extent: half side of the grid (metres): x, y ∈ [−extent, extent], ``num_per_axis``
        points per axis (so N_t = num_per_axis²), at z = ``height``.
      num_yaws: N_r yaws ``2π r / N_r``, r = 0 … N_r − 1.

    Returns:
      ``(rotations (N_t·N_r, 3, 3), translations (N_t·N_r, 3))`` float32; view
      ``i_t · N_r + i_r`` has translation i_t and yaw i_r.
    """
    if not (isinstance(num_per_axis, (int, np.integer)) and num_per_axis >= 1):
        raise ValueError(f"grid_poses: num_per_axis must be a positive integer, got {num_per_axis!r}")
    if not (isinstance(num_yaws, (int, np.integer)) and num_yaws >= 1):
        raise ValueError(f"grid_poses: num_yaws must be a positive integer, got {num_yaws!r}")
    if not np.isfinite(extent) or extent < 0:
        raise ValueError(f"grid_poses: extent must be a finite non-negative length, got {extent!r}")
    axis = np.linspace(-extent, extent, num_per_axis) if num_per_axis > 1 else np.zeros(1)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    translations = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, height)], axis=1)
    yaws = 2.0 * np.pi * np.arange(num_yaws) / num_yaws
    rotations = np.asarray(sphere.rotation_matrix(yaws), dtype=np.float32)  # (N_r, 3, 3)
    rot = np.broadcast_to(rotations[None], (len(translations), num_yaws, 3, 3)).reshape(-1, 3, 3)
    trans = np.repeat(translations, num_yaws, axis=0)
    return rot.astype(np.float32), trans.astype(np.float32)


def _one_view(image: Array, depth: Array, rotation: Array, translation: Array, fill: bool, max_depth: float):
    view, view_depth, valid = warp.synthesize_view(image, depth, rotation, translation, max_depth=max_depth)
    if fill:
        view = warp.fill_holes(view, valid)
    return view, view_depth, valid


@functools.partial(jax.jit, static_argnames=("fill_holes", "max_depth", "batch_size"))
def synthesize_views(image: Array, depth: Array, rotations: Array, translations: Array, *, fill_holes: bool = True,
                     max_depth: float = 20.0, batch_size: Optional[int] = None) -> Tuple[Array, Array, Array]:
    """All map views of one RGB-D panorama in one jit call (batched ``warp.synthesize_view``).

    Args:
      image: (H, W, 3) reference image, floating point.
      depth: (H, W) reference range map (0 = invalid).
      rotations: (N, 3, 3) and translations: (N, 3): the views' poses in the reference frame.
      fill_holes: fill each view image's holes from its valid neighbourhood (``warp.fill_holes``)
        so local features do not fire on the holes' edges; the depth keeps its holes (0).
      max_depth: the splat's soft z-buffer scale (``warp.synthesize_view``).
      batch_size: views splatted at once (vmapped) inside the call; ``lax.map`` loops over the
        chunks, so memory is bounded for large maps at the same result. None: one view per
        iteration.

    Returns:
      ``(images (N, H, W, 3), depths (N, H, W), valid (N, H, W) bool)``.
    """
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3):
        raise ValueError(f"synthesize_views: rotations must be (N, 3, 3), got shape {rotations.shape}")
    if translations.shape != (rotations.shape[0], 3):
        raise ValueError(f"synthesize_views: translations must be (N, 3) with N = {rotations.shape[0]}, "
                         f"got shape {translations.shape}")
    fn = lambda pose: _one_view(image, depth, pose[0], pose[1], fill_holes, max_depth)  # noqa: E731
    return jax.lax.map(fn, (rotations, translations), batch_size=batch_size)


def resize_panorama(pano: Array, height: int, width: int) -> Array:
    """Bilinear resize of a panorama (h, w[, C]) -> (height, width[, C]), periodic in x.

    Pixel centres map onto each other (DESIGN.md §2): an output pixel at longitude u and
    latitude v samples the input at the same (u, v). Meant for upsampling (a predicted depth
    to the features' resolution); for large downsampling use :func:`area_downsample`.
    """
    if jnp.ndim(pano) not in (2, 3):
        raise ValueError(f"resize_panorama: pano must be (H, W) or (H, W, C), got shape {jnp.shape(pano)}")
    h, w = pano.shape[:2]
    x = (jnp.arange(width, dtype=jnp.float32) + 0.5) * (w / width) - 0.5
    y = (jnp.arange(height, dtype=jnp.float32) + 0.5) * (h / height) - 0.5
    xy = jnp.stack(jnp.broadcast_arrays(x[None, :], y[:, None]), axis=-1)
    return sphere.sample(jnp.asarray(pano), xy)


def area_downsample(pano: Array, factor: int) -> Array:
    """Mean over ``factor`` × ``factor`` blocks of images (..., H, W, C) -> (..., H/f, W/f, C).

    H and W must be divisible by ``factor`` (ValueError otherwise).
    """
    pano = jnp.asarray(pano)
    *lead, h, w, c = pano.shape
    if h % factor or w % factor:
        raise ValueError(f"area_downsample: {h}x{w} is not divisible by factor {factor}")
    return pano.reshape(*lead, h // factor, factor, w // factor, factor, c).mean(axis=(-4, -2))
