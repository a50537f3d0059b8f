"""Equirectangular geometry: pixels <-> rays, depth <-> points, periodic sampling, rotations.

Conventions (DESIGN.md §2, the contract every module follows):

* Pixel centres: longitude ``u = ((x + 0.5) / W - 0.5) * 2π`` ∈ (−π, π) and latitude
  ``v = ((y + 0.5) / H - 0.5) * π`` ∈ (−π/2, π/2), with v > 0 *below* the horizon.
* Camera frame: right-handed, z up. The ray of pixel (u, v) is
  ``(cos v · sin u, cos v · cos u, −sin v)``: the centre column looks along +y, moving
  right in the image turns toward +x, the top row looks up (+z).
* Depth is *range* (Euclidean distance from the camera centre) in metres; 0 marks invalid.
  A range is never negative, NaN or infinite.
* Longitude wraps (period W in x); latitude clamps.

Every function here is unbatched (one panorama), pure, jit-able and differentiable;
batch with ``jax.vmap``. Three take a batch themselves where the rank says so without
ambiguity: ``flip`` and ``rotate`` a (B, H, W, C) stack, ``depth_to_points`` a (B, H, W)
stack of range maps. A 3-D panorama is always one (H, W, C) image — a (B, H, W) stack of
depth maps passed to ``flip`` or ``rotate`` would be read as one image with W channels, so
give such a stack a channel axis, (B, H, W, 1), or vmap.

Input checks (bad input never yields a silent wrong answer). Shapes and dtypes
are checked always (at trace time, so under ``jax.jit`` too). Values — NaN, negative
ranges, a matrix that is not a rotation — can only be checked on concrete arrays: they are
checked when a function is called eagerly, and *not* for traced arguments (under
``jax.jit``, ``jax.vmap`` or ``jax.grad``), where such values pass through unchecked: a
NaN stays NaN where it is computed with, or makes the pixels it reaches invalid where a
``> 0`` test selects them. Each function's docstring says which.
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

__all__ = [
    "pixel_lonlat",
    "lonlat_to_rays",
    "rays_to_lonlat",
    "pixel_rays",
    "lonlat_to_pixels",
    "depth_to_points",
    "points_to_pixels",
    "sample",
    "rotation_matrix",
    "rotate",
    "flip",
]


# ------------------------------------------------------------------ input checks
# Shared with warp and stretch (same layer of geometry). Static checks raise at trace time;
# the value checks look only at concrete arrays and return silently for a jax Tracer.

ROTATION_TOLERANCE = 1e-4  # max |RᵀR − I| and |det R − 1| of an accepted rotation
SINGULAR_TOLERANCE = 1e-6  # smallest / largest singular value below which a map is singular


def _is_concrete(x) -> bool:
    """True unless ``x`` is a jax Tracer (an argument traced by jit, vmap, grad...)."""
    return not isinstance(x, jax.core.Tracer)


def _matrix_text(m: np.ndarray) -> str:
    return np.array2string(np.asarray(m), precision=6, separator=", ").replace("\n", "")


def _check_range_values(where: str, name: str, depth) -> None:
    """Eager only: a range map holds finite values >= 0 (0 = invalid); ValueError otherwise."""
    if not _is_concrete(depth):
        return
    values = np.asarray(depth, dtype=np.float64)
    nan, negative = np.isnan(values), values < 0
    infinite = np.isinf(values) & ~negative
    bad = nan | negative | infinite
    if not bad.any():
        return
    parts = []
    if nan.any():
        parts.append(f"{int(nan.sum())} NaN")
    if negative.any():
        parts.append(f"{int(negative.sum())} negative (min {values[negative].min():g})")
    if infinite.any():
        parts.append(f"{int(infinite.sum())} +inf")
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    raise ValueError(
        f"{where}: {name} must be a range map of finite values >= 0 (0 marks an invalid pixel), got "
        f"{', '.join(parts)} of {values.size} values in shape {values.shape} (first at index {first})"
    )


# Eager images may stray this far outside [0, 1] (interpolation rounding) before it is an error.
IMAGE_RANGE_TOLERANCE = 1e-3


def _check_image_values(where: str, name: str, image) -> None:
    """Eager only: an image holds finite values in [0, 1] (within ``IMAGE_RANGE_TOLERANCE``)."""
    if not _is_concrete(image):
        return
    values = np.asarray(image, dtype=np.float64)
    finite = np.isfinite(values)
    if not finite.all():
        first = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"{where}: {name} must be finite RGB in [0, 1], got {int((~finite).sum())} NaN/inf of "
                         f"{values.size} values in shape {values.shape} (first at index {first})")
    if values.size and (values.min() < -IMAGE_RANGE_TOLERANCE or values.max() > 1.0 + IMAGE_RANGE_TOLERANCE):
        raise ValueError(f"{where}: {name} must be RGB in [0, 1], got values in [{values.min():g}, {values.max():g}] "
                         "(an 8-bit image? divide by 255)")


def _check_matrix_shape(where: str, name: str, matrix) -> None:
    """Always (static): ``matrix`` is (3, 3)."""
    shape = tuple(jnp.shape(matrix))
    if shape != (3, 3):
        raise ValueError(f"{where}: {name} must be a (3, 3) matrix, got shape {shape}")


def _check_finite(where: str, name: str, x) -> None:
    """Eager only: every value of ``x`` is finite."""
    if _is_concrete(x):
        values = np.asarray(x, dtype=np.float64)
        if not np.isfinite(values).all():
            raise ValueError(f"{where}: {name} must be finite, got {_matrix_text(values)}")


def _check_rotation_values(where: str, name: str, rotation) -> None:
    """Eager only: ``rotation`` is finite and a rotation (orthonormal, det +1, within 1e-4)."""
    _check_finite(where, name, rotation)
    if not _is_concrete(rotation):
        return
    m = np.asarray(rotation, dtype=np.float64)
    error = float(np.abs(m.T @ m - np.eye(3)).max())
    det = float(np.linalg.det(m))
    if error > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise ValueError(
            f"{where}: {name} must be a rotation (orthonormal with det +1, tolerance {ROTATION_TOLERANCE:g}), "
            f"got max |RᵀR − I| = {error:.3g} and det = {det:.6g} for {_matrix_text(m)}"
        )


def _check_linear_map_values(where: str, name: str, matrix) -> None:
    """Eager only: ``matrix`` is finite and invertible (any linear map, rigid or not)."""
    _check_finite(where, name, matrix)
    if not _is_concrete(matrix):
        return
    m = np.asarray(matrix, dtype=np.float64)
    singular_values = np.linalg.svd(m, compute_uv=False)
    if not singular_values[-1] > SINGULAR_TOLERANCE * singular_values[0]:
        raise ValueError(
            f"{where}: {name} must be an invertible linear map, got a singular matrix {_matrix_text(m)} "
            f"(singular values {_matrix_text(singular_values)})"
        )


def _check_points_shape(where: str, name: str, points) -> None:
    """Always (static): ``points`` is (..., 3)."""
    shape = tuple(jnp.shape(points))
    if len(shape) < 1 or shape[-1] != 3:
        raise ValueError(f"{where}: {name} must be (..., 3) points (x, y, z), got shape {shape}")


# ------------------------------------------------------------------ geometry


def pixel_lonlat(height: int, width: int) -> Tuple[Array, Array]:
    """Longitude and latitude of every pixel centre.

    Returns:
      ``(u, v)``, each float32 (H, W): u ∈ (−π, π) grows to the right, v ∈ (−π/2, π/2)
      grows downward (v > 0 below the horizon).
    """
    x = jnp.arange(width, dtype=jnp.float32)
    y = jnp.arange(height, dtype=jnp.float32)
    u = ((x + 0.5) / width - 0.5) * (2.0 * jnp.pi)
    v = ((y + 0.5) / height - 0.5) * jnp.pi
    return jnp.broadcast_to(u[None, :], (height, width)), jnp.broadcast_to(v[:, None], (height, width))


def lonlat_to_rays(u: Array, v: Array) -> Array:
    """Unit rays ``(cos v sin u, cos v cos u, −sin v)`` of longitudes/latitudes (...) -> (..., 3)."""
    cv = jnp.cos(v)
    return jnp.stack([cv * jnp.sin(u), cv * jnp.cos(u), -jnp.sin(v)], axis=-1)


def _safe_sqrt(x: Array) -> Array:
    # sqrt has an infinite derivative at 0, and jnp.where does not stop the resulting NaN in
    # reverse mode; substitute a harmless argument first, then select.
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def _safe_atan2(y: Array, x: Array) -> Array:
    # atan2's gradient is 0/0 at the origin (a point on the camera's vertical axis for the
    # longitude, the camera centre itself for the latitude): give it a defined argument there.
    degenerate = (x == 0) & (y == 0)
    return jnp.where(degenerate, 0.0, jnp.arctan2(y, jnp.where(degenerate, 1.0, x)))


def rays_to_lonlat(points: Array) -> Tuple[Array, Array]:
    """Longitude and latitude of directions (..., 3), which need not be unit length.

    NaN-free values and gradients everywhere, including the poles and the origin (where
    the angle is defined as 0). A last axis other than 3 is a ValueError.
    """
    _check_points_shape("rays_to_lonlat", "points", points)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    u = _safe_atan2(x, y)
    v = _safe_atan2(-z, _safe_sqrt(x * x + y * y))
    return u, v


def pixel_rays(height: int, width: int) -> Array:
    """Unit rays of all pixel centres: float32 (H, W, 3)."""
    return lonlat_to_rays(*pixel_lonlat(height, width))


def lonlat_to_pixels(u: Array, v: Array, height: int, width: int) -> Array:
    """Continuous pixel coordinates (..., 2) as (x, y) of longitudes/latitudes (...).

    Inverse of the pixel-centre convention: pixel centres land on integers; x is not wrapped
    (``sample`` wraps it).
    """
    x = (u / (2.0 * jnp.pi) + 0.5) * width - 0.5
    y = (v / jnp.pi + 0.5) * height - 0.5
    return jnp.stack([x, y], axis=-1)


def depth_to_points(depth: Array) -> Array:
    """3-D points (H, W, 3) in the camera frame of a range map (H, W); invalid (0) pixels map to 0.

    A (B, H, W) stack of range maps gives (B, H, W, 3) (a range map has no channel axis, so
    the rank is unambiguous); any other rank is a ValueError.

    ``depth`` must be >= 0 (0 marks an invalid pixel) and finite: a negative, NaN or
    infinite range is a ValueError — checked when called eagerly; under jit (or vmap/grad)
    it is not checked and passes through (a NaN range gives NaN points).
    """
    if jnp.ndim(depth) not in (2, 3):
        raise ValueError(f"depth_to_points: depth must be a range map (H, W) or a stack (B, H, W), "
                         f"got shape {jnp.shape(depth)}")
    _check_range_values("depth_to_points", "depth", depth)
    height, width = depth.shape[-2:]
    return pixel_rays(height, width) * depth[..., None]


def points_to_pixels(points: Array, height: int, width: int) -> Tuple[Array, Array]:
    """Project camera-frame points (..., 3) into an H × W panorama.

    Returns:
      ``(xy, range)``: float (..., 2) pixel coordinates (x, y) in the pixel-centre
      convention (x ∈ [−0.5, W − 0.5), y ∈ [−0.5, H − 0.5]) and the range (...) of each point.

    Points whose last axis is not 3 are a ValueError.
    """
    _check_points_shape("points_to_pixels", "points", points)
    u, v = rays_to_lonlat(points)
    distance = _safe_sqrt(jnp.sum(points * points, axis=-1))
    return lonlat_to_pixels(u, v, height, width), distance


def _wrap_rows(image: Array) -> Tuple[Array, int]:
    """(H, W) or (H, W, C) -> (H*W, C) flat rows for a single gather, and the channel count."""
    if image.ndim == 2:
        return image.reshape(-1, 1), 0
    if image.ndim == 3:
        return image.reshape(-1, image.shape[-1]), image.shape[-1]
    raise ValueError(f"sample expects an (H, W) or (H, W, C) panorama, got shape {image.shape}")


def sample(image: Array, xy: Array, *, mode: str = "bilinear") -> Array:
    """Sample a panorama at continuous pixel coordinates, periodic in x, clamped in y.

    Args:
      image: (H, W) or (H, W, C) panorama.
      xy: (..., 2) float pixel coordinates (x, y), pixel centres on integers. x wraps with
        period W (x = −0.5 is the even blend of the last and first columns); y is clamped to
        [0, H − 1]. A last axis other than 2 is a ValueError.
      mode: ``"bilinear"`` (differentiable in the image and the coordinates) or ``"nearest"``.

    Returns:
      (...) for an (H, W) image, (..., C) for an (H, W, C) image. ``"nearest"`` keeps the
      image's dtype; ``"bilinear"`` blends in floating point (an integer image gives floats).
    """
    xy_shape = tuple(jnp.shape(xy))
    if len(xy_shape) < 1 or xy_shape[-1] != 2:
        raise ValueError(f"sample: xy must be (..., 2) pixel coordinates (x, y), got shape {xy_shape}")
    height, width = image.shape[:2]
    flat, channels = _wrap_rows(image)
    x = xy[..., 0]
    y = jnp.clip(xy[..., 1], 0.0, height - 1.0)
    if mode == "nearest":
        xi = jnp.mod(jnp.round(x).astype(jnp.int32), width)
        yi = jnp.clip(jnp.round(y).astype(jnp.int32), 0, height - 1)
        out = flat[yi * width + xi]
    elif mode == "bilinear":
        x0f = jnp.floor(x)
        y0f = jnp.floor(y)
        fx = (x - x0f)[..., None]
        fy = (y - y0f)[..., None]
        x0 = jnp.mod(x0f.astype(jnp.int32), width)
        x1 = jnp.mod(x0 + 1, width)
        y0 = jnp.clip(y0f.astype(jnp.int32), 0, height - 1)
        y1 = jnp.minimum(y0 + 1, height - 1)
        top = flat[y0 * width + x0] * (1.0 - fx) + flat[y0 * width + x1] * fx
        bottom = flat[y1 * width + x0] * (1.0 - fx) + flat[y1 * width + x1] * fx
        out = top * (1.0 - fy) + bottom * fy
    else:
        raise ValueError(f"unknown sampling mode {mode!r}; expected 'bilinear' or 'nearest'")
    return out[..., 0] if channels == 0 else out


def _axis_rotation(angle: Array, axis: int) -> Array:
    """Right-handed rotation by ``angle`` about coordinate axis 0 (x), 1 (y) or 2 (z)."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    if axis == 0:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == 1:
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def rotation_matrix(yaw, pitch=0.0, roll=0.0) -> Array:
    """Camera orientation (3, 3) from yaw, pitch and roll in radians (scalars or (...) arrays).

    ``R = Rz(−yaw) · Rx(pitch) · Ry(roll)`` with Rx, Ry, Rz the right-handed rotations about
    the camera axes x (right), y (forward), z (up), applied intrinsically in the order yaw,
    then pitch, then roll:

    * yaw turns the camera to the *right* (toward +x): the forward axis of the rotated camera
      points at longitude ``u = yaw`` (so yaw follows the image's longitude convention);
    * pitch > 0 tilts the forward axis up;
    * roll > 0 turns the up axis toward +x (clockwise as seen from behind the camera).

    The columns of R are the rotated camera's axes in the original frame, so a point p of
    the original frame has coordinates ``Rᵀ p`` in the rotated camera (DESIGN.md §2 poses).
    Returns (..., 3, 3) for batched angles.
    """
    yaw, pitch, roll = (jnp.asarray(a, dtype=jnp.float32) for a in (yaw, pitch, roll))
    return _axis_rotation(-yaw, 2) @ _axis_rotation(pitch, 0) @ _axis_rotation(roll, 1)


def rotate(pano: Array, rotation: Array, *, mode: str = "bilinear") -> Array:
    """The panorama seen by a camera at the same centre with orientation ``rotation``.

    Args:
      pano: (H, W) or (H, W, C): an image or a range map (a pure rotation leaves ranges
        unchanged, so a depth map is rotated like an image; use ``mode="nearest"`` for depth
        with holes to avoid blending valid ranges with zeros). A 4-D (B, H, W, C) array is
        a batch, each panorama rotated by the same ``rotation`` (vmap for one rotation per
        panorama). A 3-D array is always one (H, W, C) panorama: give a (B, H, W) stack of
        depth maps a channel axis, or vmap. Other ranks are a ValueError. With
        ``mode="bilinear"`` the panorama must be floating point (an image in [0, 1]); an
        integer or boolean one is a TypeError (``mode="nearest"`` takes any dtype).
      rotation: (3, 3) orientation of the new camera in the source camera frame: a rotation.
        Another shape is a ValueError (always); a non-finite matrix, or one that is not
        orthonormal with det +1 (tolerance 1e-4), is a ValueError — checked when called
        eagerly; under jit it is not checked (a NaN rotation gives NaN pixels with
        ``mode="bilinear"``, arbitrary ones with ``"nearest"``).

    Returns:
      Same shape as ``pano``: pixel ray d of the new camera looks along ``R d`` in the source
      frame, where the source is sampled.
    """
    ndim = jnp.ndim(pano)
    if ndim not in (2, 3, 4):
        raise ValueError(f"rotate: pano must be a panorama (H, W) or (H, W, C), or a batch (B, H, W, C), "
                         f"got shape {jnp.shape(pano)}")
    _check_matrix_shape("rotate", "rotation", rotation)
    if mode == "bilinear" and not jnp.issubdtype(pano.dtype, jnp.floating):
        raise TypeError(f"rotate: pano must be floating point for mode='bilinear' (an image in [0, 1]), "
                        f"got dtype {pano.dtype}; convert it, or use mode='nearest'")
    _check_rotation_values("rotate", "rotation", rotation)
    if ndim == 4:
        return jax.vmap(lambda p: _rotate_one(p, rotation, mode))(pano)
    return _rotate_one(pano, rotation, mode)


def _rotate_one(pano: Array, rotation: Array, mode: str) -> Array:
    height, width = pano.shape[:2]
    source_dirs = pixel_rays(height, width) @ rotation.T
    u, v = rays_to_lonlat(source_dirs)
    return sample(pano, lonlat_to_pixels(u, v, height, width), mode=mode)


def flip(pano: Array) -> Array:
    """Horizontal mirror (H, W[, C]) -> same shape: longitude u maps to −u, exactly.

    A 4-D (B, H, W, C) array is a batch: each panorama is mirrored (axis 2). A 3-D array is
    always one (H, W, C) panorama — a (B, H, W) stack of depth maps would be flipped upside
    down, so give it a channel axis or vmap. Other ranks are a ValueError.
    """
    ndim = jnp.ndim(pano)
    if ndim in (2, 3):
        return jnp.flip(pano, axis=1)
    if ndim == 4:
        return jnp.flip(pano, axis=2)
    raise ValueError(f"flip: pano must be a panorama (H, W) or (H, W, C), or a batch (B, H, W, C), "
                     f"got shape {jnp.shape(pano)}")
