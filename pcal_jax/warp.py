"""View synthesis between panoramas: forward splatting to a new pose, and backward warping.

Relative poses follow DESIGN.md §2: ``(rotation, translation) = (R, t)`` puts the new camera
at t in the source camera frame with orientation R, so a source point p has coordinates
``Rᵀ (p − t)`` in the new camera. ``rotation`` may be any invertible linear map (e.g.
``stretch.stretch_transform(k)``), which the formulas below never assume orthonormal
except where a function says so.

Input checks, as in ``sphere``: shapes and dtypes always (at trace time, so
under jit too); values only when a function is called eagerly. Images are floating point
([0, 1] by the project's conventions): an integer image is a TypeError. A pose's
``rotation`` must be (3, 3) and ``translation`` (3,) (always); eagerly, both must be finite
and the rotation an invertible (not necessarily orthonormal) map, else ValueError. A range
map must be finite and >= 0 (0 marks an invalid pixel), else ValueError (eagerly). Under
jit (or vmap/grad) the values are not checked and pass through: a NaN stays NaN, or (a NaN
range, selected by ``depth > 0``) leaves invalid pixels; each docstring says which.
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp

from pcal_jax import sphere

Array = jax.Array

__all__ = ["transform_points", "synthesize_view", "fill_holes", "backward_warp", "sample_relative_pose"]


def transform_points(points: Array, rotation: Array, translation: Array) -> Array:
    """Source-frame points (..., 3) -> new-camera coordinates ``Rᵀ (p − t)`` (..., 3).

    ``rotation`` is any invertible (3, 3) linear map (a rotation, or a stretch
    ``diag(k, k, 1)``), ``translation`` a (3,) vector. Wrong shapes are a ValueError; a
    non-finite pose or a singular map is a ValueError — checked when called eagerly; under
    jit it is not checked and a NaN passes through as NaN.
    """
    sphere._check_points_shape("transform_points", "points", points)
    _check_pose("transform_points", rotation, translation)
    return (points - translation) @ rotation


def _check_pose(where: str, rotation: Array, translation: Array) -> None:
    """Shapes always; eagerly also finite values and an invertible ``rotation``."""
    shape = tuple(jnp.shape(rotation))
    if shape != (3, 3):
        raise ValueError(f"{where}: rotation must be (3, 3), got shape {shape}")
    shape = tuple(jnp.shape(translation))
    if shape != (3,):
        raise ValueError(f"{where}: translation must be (3,), got shape {shape}")
    sphere._check_linear_map_values(where, "rotation", rotation)
    sphere._check_finite(where, "translation", translation)


def _check_float_image(where: str, image: Array) -> None:
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise TypeError(f"{where}: image must be floating point (an image in [0, 1]), got dtype {image.dtype}")


def _check_rgbd(image: Array, depth: Array, where: str = "") -> None:
    if image.ndim != 3 or depth.ndim != 2 or image.shape[:2] != depth.shape:
        raise ValueError(
            f"{where}: expected image (H, W, C) and depth (H, W) of the same size, got {image.shape} and {depth.shape}"
        )
    _check_float_image(where, image)


def _splat_targets(xy: Array, height: int, width: int) -> Tuple[Array, Array]:
    """Flat indices (N, 4) and bilinear weights (N, 4) of the 4 pixels around each point (N, 2).

    x wraps with period W; neighbours above the first or below the last row get weight 0.
    """
    x, y = xy[:, 0], xy[:, 1]
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0f, y - y0f
    x0 = jnp.mod(x0f.astype(jnp.int32), width)
    x1 = jnp.mod(x0 + 1, width)
    y0 = y0f.astype(jnp.int32)
    y1 = y0 + 1
    xs = jnp.stack([x0, x1, x0, x1], axis=1)
    ys = jnp.stack([y0, y0, y1, y1], axis=1)
    weights = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    inside = (ys >= 0) & (ys < height)
    index = jnp.clip(ys, 0, height - 1) * width + xs
    return index, jnp.where(inside, weights, 0.0)


def synthesize_view(
    image: Array,
    depth: Array,
    rotation: Array,
    translation: Array,
    *,
    max_depth: float = 20.0,
    min_weight: float = 1e-3,
) -> Tuple[Array, Array, Array]:
    """Forward-splat an RGB-D panorama into a camera at a new pose.

    Every valid source pixel is moved to the new camera and splatted bilinearly onto its 4
    neighbouring pixels with weight ``bilinear · exp(−2 · range / max_depth)`` (a soft
    z-buffer favouring near surfaces); accumulated colours and ranges are normalised by the
    weight sum, and a pixel is valid where that sum exceeds ``min_weight``. Splatting wraps
    in x. Differentiable w.r.t. image, depth and pose.

    Args:
      image: (H, W, C) source image, floating point (an integer image is a TypeError: it
        would quantise the splat's weights and ranges).
      depth: (H, W) source range map; pixels with depth 0 are not splatted. Negative, NaN
        or infinite ranges are a ValueError — checked when called eagerly; under jit they
        are not checked: such a pixel fails ``depth > 0`` and is not splatted, and a NaN
        or infinite one may also leave holes (invalid pixels) or NaN where it lands.
      rotation: (3, 3) orientation R of the new camera in the source frame; any invertible
        map is accepted (``stretch.stretch_transform(k)`` splats the stretched scene).
        Non-finite or singular: ValueError, checked when called eagerly (under jit a NaN
        rotation leaves every pixel invalid).
      translation: (3,) position t of the new camera in the source frame (metres); finite
        (checked when called eagerly).

    Returns:
      ``(image, depth, valid)``: (H, W, C) image and (H, W) range seen from the new camera,
      both 0 where invalid, and the (H, W) boolean validity mask.
    """
    _check_rgbd(image, depth, "synthesize_view")
    _check_pose("synthesize_view", rotation, translation)
    sphere._check_range_values("synthesize_view", "depth", depth)
    height, width, channels = image.shape
    points = transform_points(sphere.depth_to_points(depth), rotation, translation).reshape(-1, 3)
    xy, ranges = sphere.points_to_pixels(points, height, width)
    index, bilinear = _splat_targets(xy, height, width)
    source_valid = (depth.reshape(-1) > 0).astype(image.dtype)
    weights = bilinear * (jnp.exp(-2.0 * ranges / max_depth) * source_valid)[:, None]  # (N, 4)
    values = jnp.concatenate([image.reshape(-1, channels), ranges[:, None]], axis=1)  # (N, C + 1)
    flat_index = index.reshape(-1)
    weight_sum = jnp.zeros(height * width, image.dtype).at[flat_index].add(weights.reshape(-1))
    weighted = (weights[:, :, None] * values[:, None, :]).reshape(-1, channels + 1)
    accumulated = jnp.zeros((height * width, channels + 1), image.dtype).at[flat_index].add(weighted)
    valid = weight_sum > min_weight
    # Guarded division: the unselected branch must not produce inf/NaN gradients.
    out = jnp.where(valid[:, None], accumulated / jnp.where(valid, weight_sum, 1.0)[:, None], 0.0)
    out = out.reshape(height, width, channels + 1)
    return out[..., :channels], out[..., channels], valid.reshape(height, width)


def fill_holes(image: Array, valid: Array) -> Array:
    """Fill the invalid pixels of a panorama from its valid neighbourhood (push-pull).

    Valid pixels are kept exactly; each hole takes the weighted mean of the valid pixels
    of the finest 2^l × 2^l block (an image pyramid, periodic in x by construction) that
    contains any. Forward splatting leaves holes — disocclusions, and speckle near the
    poles where a translated view magnifies the source — and a depth network that never
    saw black holes in training predicts the whole view badly around them (measured:
    docs/decisions.md, "Filling the splat's holes"); the loss still uses only the valid pixels.

    Args:
      image: (H, W, C) image, floating point (TypeError otherwise); H and W need not be
        powers of two (odd levels stop early).
      valid: (H, W) boolean mask of the pixels to keep (another dtype is a TypeError).

    Returns:
      (H, W, C) image with every pixel filled where any pixel is valid.
    """
    if image.ndim != 3 or valid.shape != image.shape[:2]:
        raise ValueError(f"fill_holes expects image (H, W, C) and valid (H, W), got {image.shape} and {valid.shape}")
    _check_float_image("fill_holes", image)
    if valid.dtype != jnp.bool_:
        raise TypeError(f"fill_holes: valid must be a boolean mask, got dtype {valid.dtype}")
    weight = valid.astype(image.dtype)[..., None]
    levels = [(image * weight, weight)]
    while levels[-1][1].shape[0] % 2 == 0 and levels[-1][1].shape[1] % 2 == 0 and levels[-1][1].shape[0] > 1:
        p, w = levels[-1]
        pool = lambda x: x.reshape(x.shape[0] // 2, 2, x.shape[1] // 2, 2, x.shape[2]).mean(axis=(1, 3))  # noqa: E731
        levels.append((pool(p), pool(w)))
    filled = None
    for p, w in reversed(levels):
        has = w > 0
        own = p / jnp.where(has, w, 1.0)
        if filled is None:
            filled = jnp.where(has, own, 0.0)
        else:
            coarse = jnp.repeat(jnp.repeat(filled, 2, axis=0), 2, axis=1)
            filled = jnp.where(has, own, coarse)
    return jnp.where(valid[..., None], image, filled)


def backward_warp(image: Array, depth: Array, rotation: Array, translation: Array) -> Tuple[Array, Array]:
    """Render the source ``image`` from a new camera whose own range map is ``depth``.

    Each new-camera pixel with range d > 0 is lifted to ``q = d · ray``, mapped back to the
    source frame as ``p = R q + t`` and the source image is sampled there (bilinear,
    periodic in x). Differentiable w.r.t. the image, the depth and the pose.

    Args:
      image: (H, W, C) source image, floating point (TypeError otherwise).
      depth: (H, W) range map of the *new* camera; 0 marks an invalid pixel. Negative, NaN
        or infinite ranges are a ValueError — checked when called eagerly; under jit they
        are not checked: a negative or NaN range fails ``depth > 0`` and comes out as an
        invalid pixel, an infinite one as NaN.
      rotation, translation: pose of the new camera in the source frame, (3, 3) and (3,);
        the rotation may be any invertible map. Non-finite values or a singular map are a
        ValueError, checked when called eagerly (under jit a NaN pose gives NaN pixels).

    Returns:
      ``(image, valid)``: (H, W, C) warped image (0 where invalid) and the (H, W) mask depth > 0.
    """
    _check_rgbd(image, depth, "backward_warp")
    _check_pose("backward_warp", rotation, translation)
    sphere._check_range_values("backward_warp", "depth", depth)
    height, width = depth.shape
    points = sphere.depth_to_points(depth) @ rotation.T + translation
    xy, _ = sphere.points_to_pixels(points, height, width)
    valid = depth > 0
    warped = sphere.sample(image, xy)
    return jnp.where(valid[..., None], warped, 0.0), valid


def sample_relative_pose(key: Array, *, max_translation: float = 0.5, max_yaw: float = 2.0 * jnp.pi) -> Tuple[Array, Array]:
    """Random relative pose of a synthetic view (DESIGN.md §3).

    Translation uniform in [−max_translation, max_translation] per axis (metres), yaw uniform
    in [0, max_yaw); no pitch or roll (cameras stay upright).

    Returns:
      ``(rotation (3, 3), translation (3,))``.
    """
    key_t, key_r = jax.random.split(key)
    translation = jax.random.uniform(key_t, (3,), minval=-max_translation, maxval=max_translation)
    yaw = jax.random.uniform(key_r, (), minval=0.0, maxval=max_yaw)
    return sphere.rotation_matrix(yaw), translation
