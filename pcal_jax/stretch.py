"""Differentiable panorama stretch (HorizonNet's ``pano_stretch`` with kx = ky = k).

Stretching by k shows the scene scaled *horizontally* by k about the camera's vertical
axis, heights kept: a 3-D point at horizontal distance ρ and height h moves to (kρ, h).
Because both horizontal axes scale alike, longitudes are unchanged and only latitudes
move: an output pixel at latitude v shows the source latitude ``atan2(k sin v, cos v)``
(tan v_src = k tan v). Written with ``atan2`` there is no division at all — HorizonNet's
general kx ≠ ky form divides by sin u and cos v; ours has no singular point, including
u = 0 and the poles.

Depth maps are stretched with the exact range of the scaled point,
``r' = r · sqrt(k² cos² v_src + sin² v_src)``, not the unit-sphere approximation.
``k`` may be a traced scalar, so a vmapped batch can use a different k per sample.

Input checks: k must be a real number (a string, bool, None or complex value is
a TypeError, always) and a scalar (ValueError, always); k <= 0, NaN or inf is a ValueError
when k is concrete (an eager call) — under jit or vmap k is not checked: a NaN k passes
through as NaN pixels, and k <= 0 gives a meaningless (collapsed or upside-down) panorama.
A range map must be finite and >= 0 (0 marks an invalid pixel): ValueError, checked when
called eagerly; under jit it is not checked: such a pixel fails ``depth > 0`` and counts
as invalid, and a NaN may leak into the neighbouring output pixels as NaN.

This module also holds the scene-size rule of Eq. 1 (``SceneSizeRule``, ``scene_size``) and
the stretch factors it implies, used by the synthetic views and by the stretch loss alike.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import sphere, validate

Array = jax.Array

__all__ = [
    "source_latitude",
    "stretch_image",
    "stretch_depth",
    "stretch_transform",
    "SceneSizeRule",
    "SceneSize",
    "scene_size",
    "loss_factors",
    "view_factor",
]


def source_latitude(v: Array, k) -> Array:
    """Latitude in the unstretched panorama of output latitude ``v`` (...) under stretch k > 0."""
    return jnp.arctan2(k * jnp.sin(v), jnp.cos(v))


def _source_pixels(height: int, width: int, k) -> tuple[Array, Array]:
    u, v = sphere.pixel_lonlat(height, width)
    v_src = source_latitude(v, k)
    return sphere.lonlat_to_pixels(u, v_src, height, width), v_src


def _check_k(k, where: str) -> Array:
    """k as a float32 scalar: TypeError unless a real number, ValueError unless a scalar;
    eagerly (k concrete) also ValueError unless finite and > 0."""
    if isinstance(k, (str, bytes, bool, np.bool_)) or k is None:
        raise TypeError(f"{where}: stretch factor k must be a real number, got {type(k).__name__} {k!r}")
    dtype = k.dtype if hasattr(k, "dtype") else np.asarray(k).dtype
    if dtype == np.bool_ or not (jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.floating)):
        raise TypeError(f"{where}: stretch factor k must be a real number, got dtype {dtype} ({k!r})")
    k = jnp.asarray(k, dtype=jnp.float32)
    if k.ndim != 0:
        raise ValueError(f"{where}: stretch factor k must be a scalar (vmap for per-sample k), got shape {k.shape}")
    if sphere._is_concrete(k):
        value = float(k)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{where}: stretch factor k must be finite and > 0, got k = {value}")
    return k


def stretch_image(image: Array, k) -> Array:
    """Pano-stretch an image (H, W, C) or (H, W) by k (scalar > 0) -> same shape, bilinear.

    k: a real scalar; non-numeric is a TypeError, k <= 0, NaN or inf a ValueError (checked
    when called eagerly; under jit a NaN k gives NaN pixels).
    """
    if image.ndim not in (2, 3):
        raise ValueError(f"stretch_image expects (H, W) or (H, W, C), got shape {image.shape}")
    k = _check_k(k, "stretch_image")
    xy, _ = _source_pixels(image.shape[0], image.shape[1], k)
    return sphere.sample(image, xy)


def stretch_depth(depth: Array, k, *, min_weight: float = 0.5) -> Array:
    """Pano-stretch a range map (H, W) by k with the exact range correction -> (H, W).

    Invalid pixels (0) are excluded from the bilinear interpolation: an output pixel takes
    the normalised blend of its valid source neighbours, and is 0 (invalid) when their
    bilinear weight is below ``min_weight``.

    ``depth`` must be finite and >= 0 (0 marks an invalid pixel) and k a real scalar > 0:
    a negative/NaN/infinite range or k <= 0/NaN/inf is a ValueError, a non-numeric k a
    TypeError. The values are checked when called eagerly; under jit they are not: a NaN
    k passes through as NaN; a negative or NaN range fails ``depth > 0`` and counts as
    invalid, and a NaN may leak into the neighbouring output pixels as NaN.
    """
    if depth.ndim != 2:
        raise ValueError(f"stretch_depth expects a range map (H, W), got shape {depth.shape}")
    k = _check_k(k, "stretch_depth")
    sphere._check_range_values("stretch_depth", "depth", depth)
    xy, v_src = _source_pixels(depth.shape[0], depth.shape[1], k)
    valid = (depth > 0).astype(depth.dtype)
    weight = sphere.sample(valid, xy)
    blended = sphere.sample(depth * valid, xy)
    ok = weight >= min_weight
    source_range = jnp.where(ok, blended / jnp.where(ok, weight, 1.0), 0.0)
    scale = jnp.sqrt((k * jnp.cos(v_src)) ** 2 + jnp.sin(v_src) ** 2)  # > 0 for k > 0: no guard needed
    return source_range * scale


def stretch_transform(k) -> Array:
    """The linear map (3, 3) ``diag(k, k, 1)`` that a stretch by k applies to camera-frame points.

    Used as the "rotation" of the view transform ``Rᵀ (p − t)`` (symmetric, t = 0) when a
    stretched image plays the role of a synthetic view.

    k: a real scalar (TypeError / ValueError otherwise); k <= 0, NaN or inf is a ValueError
    when called eagerly (under jit a NaN k gives a NaN matrix).
    """
    k = _check_k(k, "stretch_transform")
    return jnp.diag(jnp.stack([k, k, jnp.ones_like(k)]))


# ------------------------------------------------------------------ scene size (Eq. 1)


@dataclasses.dataclass(frozen=True)
class SceneSizeRule:
    """When a scene counts as small or large (Eq. 1), and how far a stretch moves it.

    A scene is *small* when the mean predicted range over valid pixels is below ``low`` and
    *large* when it is above ``high``; ``sigma`` (σ) is the stretch base. ``log_depth``
    compares the mean of log range instead (the official code's form, with low 0.1 and
    high 0.9 — about 1.1 m and 2.5 m; the paper's text states 1 m and 2.5 m on mean range).
    """

    low: float = 1.0
    high: float = 2.5
    sigma: float = 0.8
    log_depth: bool = False

    def __post_init__(self):
        """Types and ranges of every field (``validate``): InvalidValue naming the field and value.
        ``low``/``high`` may be negative (log thresholds) or infinite (never small / large)."""
        validate.number("SceneSizeRule.low", self.low, finite=False)
        validate.number("SceneSizeRule.high", self.high, finite=False)
        validate.number("SceneSizeRule.sigma", self.sigma, low=0, high=1, low_open=True, high_open=True)
        validate.flag("SceneSizeRule.log_depth", self.log_depth)
        if not self.low < self.high:
            raise validate.InvalidValue(f"SceneSizeRule needs low < high, got low={self.low}, high={self.high}")


class SceneSize(NamedTuple):
    """``small``, ``large``: () booleans of one panorama (a leading axis when vmapped)."""

    small: Array
    large: Array


def scene_size(depth: Array, rule: SceneSizeRule) -> SceneSize:
    """Eq. 1's decision for one predicted range map (H, W); valid pixels (> 0) only.

    Carries no gradient (the decision is discrete). Both the synthetic views and the stretch
    loss take this one result, so an image is never judged twice.
    """
    if depth.ndim != 2:
        raise ValueError(f"scene_size expects a range map (H, W), got shape {depth.shape}")
    depth = jax.lax.stop_gradient(depth)
    valid = depth > 0
    # The log of a guarded argument: invalid pixels are 0 and would give -inf.
    values = jnp.log(jnp.where(valid, depth, 1.0)) if rule.log_depth else depth
    stat = jnp.where(valid, values, 0.0).sum() / jnp.maximum(valid.sum(), 1)
    return SceneSize(stat < rule.low, stat > rule.high)


def loss_factors(size: SceneSize, sigma: float) -> Array:
    """The two stretch factors (2,) of Eq. 1's loss: {σ, σ²} for a large scene, else {1/σ, 1/σ²}.

    (A mid-sized scene gets the small-scene pair; the loss switches itself off for it.)
    """
    return jnp.where(
        size.large,
        jnp.array([sigma, sigma**2], jnp.float32),
        jnp.array([1.0 / sigma, 1.0 / sigma**2], jnp.float32),
    )


def view_factor(key: Array, size: SceneSize, sigma: float) -> Array:
    """A random stretch factor () for a synthetic view: k = σ^(−e) for a small scene (enlarged),
    σ^e for a large one (shrunk), e ~ U(1, 2) (the ranges of Eq. 1's loss); 1 otherwise."""
    exponent = jax.random.uniform(key, (), minval=1.0, maxval=2.0)
    return jnp.where(size.small, sigma ** (-exponent), jnp.where(size.large, sigma**exponent, 1.0))
