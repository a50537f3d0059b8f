"""F_style: AdaIN-style transfer used by the UDA baselines (T2Net, CrDoCo, feature consistency).

No pretrained VGG can be downloaded here (DESIGN.md §4), so the default transfer is AdaIN
on *image statistics*: the content image is split into the bands of a Laplacian stack
(a Laplacian pyramid without the subsampling, so any H × W works and the bands add back to
the image exactly), each band's per-channel mean and standard deviation are replaced by the
style image's for the same band, and the bands are summed and clipped to [0, 1]. Fine bands
carry texture/noise statistics, the low-pass residual carries colour and brightness.

A user with a real encoder/decoder plugs it in through ``encoder=`` / ``decoder=``: AdaIN is
then applied to the encoder's feature maps (Huang & Belongie 2017) and decoded.

Blurs are periodic in x (the panorama wraps) and clamp in y, as every sampler here.
Unbatched; batch with ``jax.vmap`` (``adain`` also takes a (B, H, W, 3) batch of contents itself).

Input checks: shapes, dtypes and the static arguments (``sigma``, ``levels``, ``eps``) always,
under ``jax.jit`` too; image values (finite, in [0, 1]) only on eager calls — under jit, vmap
or grad a NaN passes through (the output is NaN where it reaches).
"""

from __future__ import annotations

from typing import Callable, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import sphere, validate

Array = jax.Array

__all__ = ["gaussian_blur", "laplacian_stack", "channel_stats", "adain_features", "adain"]


def _check_float(where: str, name: str, image) -> None:
    if not jnp.issubdtype(jnp.result_type(image), jnp.floating):
        raise TypeError(f"{where}: {name} must be floating point (an image in [0, 1]), got dtype {jnp.result_type(image)}")


def _gaussian_taps(sigma: float) -> np.ndarray:
    radius = max(1, int(np.ceil(2.5 * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    taps = np.exp(-0.5 * (x / sigma) ** 2)
    return (taps / taps.sum()).astype(np.float32)


def _blur_matrix(size: int, sigma: float, periodic: bool) -> np.ndarray:
    """(size, size) matrix of a 1-D Gaussian blur, wrapping (periodic) or edge-clamped.

    A blur as one small matmul per axis compiles and differentiates far faster than a
    loop of shifted slices, and folds the boundary rule into the matrix.
    """
    taps = _gaussian_taps(sigma)
    radius = len(taps) // 2
    matrix = np.zeros((size, size), np.float64)
    rows = np.arange(size)
    for offset, w in zip(range(-radius, radius + 1), taps):
        cols = np.mod(rows + offset, size) if periodic else np.clip(rows + offset, 0, size - 1)
        np.add.at(matrix, (rows, cols), w)
    return matrix.astype(np.float32)


def gaussian_blur(image: Array, sigma: float) -> Array:
    """Separable Gaussian blur of a panorama (H, W, C) -> (H, W, C); wraps in x, clamps in y.

    Checked always: ``image`` (H, W, C) floating point, ``sigma`` a finite number > 0 (static).
    """
    if jnp.ndim(image) != 3:
        raise ValueError(f"gaussian_blur expects an image (H, W, C), got shape {jnp.shape(image)}")
    _check_float("gaussian_blur", "image", image)
    validate.number("gaussian_blur: sigma", sigma, positive=True)
    height, width = image.shape[:2]
    along_x = jnp.asarray(_blur_matrix(width, float(sigma), periodic=True))
    along_y = jnp.asarray(_blur_matrix(height, float(sigma), periodic=False))
    out = jnp.einsum("hwc,vw->hvc", image, along_x)
    return jnp.einsum("hwc,yh->ywc", out, along_y)


def laplacian_stack(image: Array, *, levels: int = 3) -> List[Array]:
    """Band-pass decomposition ``[B_0, …, B_{L−1}, G_L]`` of an image (H, W, C), each (H, W, C).

    ``G_0 = image``, ``G_{i+1} = blur(G_i, σ = 2^i)``, ``B_i = G_i − G_{i+1}``; the bands sum
    back to the image exactly (telescoping). ``levels = 0`` returns ``[image]``. ``levels``
    must be an integer >= 0 (checked).
    """
    validate.number("laplacian_stack: levels", levels, integer=True, low=0)
    bands = []
    current = image
    for i in range(levels):
        low = gaussian_blur(current, 2.0**i)
        bands.append(current - low)
        current = low
    bands.append(current)
    return bands


def channel_stats(x: Array, *, eps: float = 1e-5):
    """Per-channel mean and standard deviation over all positions of (..., C) -> ((C,), (C,)).

    ``std = sqrt(var + eps)``: eps keeps the square root's gradient finite on a constant
    channel and the later division defined. Checked: ``x`` at least 1-D, ``eps`` a finite number > 0.
    """
    if jnp.ndim(x) < 1:
        raise ValueError(f"channel_stats expects features (..., C), got shape {jnp.shape(x)}")
    validate.number("channel_stats: eps", eps, positive=True)
    flat = x.reshape(-1, x.shape[-1])
    mean = jnp.mean(flat, axis=0)
    var = jnp.mean((flat - mean) ** 2, axis=0)
    return mean, jnp.sqrt(var + eps)


def adain_features(content: Array, style: Array, *, eps: float = 1e-5) -> Array:
    """AdaIN: content features (..., C) renormalised to the style's per-channel mean/std.

    ``(c − μ_c) / σ_c · σ_s + μ_s`` with statistics over all positions; content and style
    may have different spatial sizes. Returns the content's shape.
    """
    for name, x in (("content", content), ("style", style)):
        if jnp.ndim(x) < 1:
            raise ValueError(f"adain_features: {name} must be features (..., C), got shape {jnp.shape(x)}")
    if content.shape[-1] != style.shape[-1]:
        raise ValueError(
            f"content and style need the same number of channels, got {content.shape[-1]} and {style.shape[-1]}"
        )
    mean_c, std_c = channel_stats(content, eps=eps)
    mean_s, std_s = channel_stats(style, eps=eps)
    return (content - mean_c) / std_c * std_s + mean_s


def adain(
    content: Array,
    style: Array,
    *,
    levels: int = 3,
    eps: float = 1e-5,
    encoder: Optional[Callable[[Array], Array]] = None,
    decoder: Optional[Callable[[Array], Array]] = None,
) -> Array:
    """F_style(content, style): the content image with the style image's statistics.

    Default (no encoder): per band of a Laplacian stack of ``levels`` band-pass levels plus
    the low-pass residual, ``B'_i = AdaIN(B_i(content), B_i(style))``, output
    ``clip(Σ_i B'_i, 0, 1)``. With ``encoder``/``decoder`` (both required together):
    ``clip(decoder(AdaIN(encoder(content), encoder(style))), 0, 1)``. Differentiable in
    both images.

    Checked always: ``content`` and ``style`` floating-point RGB, ``levels`` an integer >= 0,
    ``eps`` > 0; on eager calls only, both images finite and in [0, 1].

    Args:
      content: (H, W, 3) image in [0, 1] whose structure is kept, or a batch (B, H, W, 3)
        (then ``adain`` vmaps itself over it, with one style or a batch of B styles).
      style: (H', W', 3) image in [0, 1] whose statistics are imposed (any size), or (B, H', W', 3).
      levels: band-pass levels of the stack (0: global per-channel AdaIN).
      eps: variance floor of the statistics.
      encoder: optional (H, W, 3) -> (h, w, C) feature extractor.
      decoder: optional (h, w, C) -> (H, W, 3) inverse of ``encoder``.

    Returns:
      (H, W, 3) stylised image in [0, 1] ((B, H, W, 3) for a batch).
    """
    options = dict(levels=levels, eps=eps, encoder=encoder, decoder=decoder)
    if jnp.ndim(content) == 4 and jnp.shape(content)[-1] == 3:
        if jnp.ndim(style) == 4:
            if jnp.shape(style)[0] != jnp.shape(content)[0]:
                raise ValueError(f"adain: a batch of styles must match the batch of contents, got shapes "
                                 f"{jnp.shape(content)} and {jnp.shape(style)}")
            return jax.vmap(lambda c, s: adain(c, s, **options))(content, style)
        return jax.vmap(lambda c: adain(c, style, **options))(content)
    for name, image in (("content", content), ("style", style)):
        if jnp.ndim(image) != 3 or jnp.shape(image)[-1] != 3:
            raise ValueError(f"{name} must be an RGB image (H, W, 3), got shape {jnp.shape(image)}")
        _check_float("adain", name, image)
        sphere._check_image_values("adain", name, image)
    validate.number("adain: levels", levels, integer=True, low=0)
    validate.number("adain: eps", eps, positive=True)
    if (encoder is None) != (decoder is None):
        raise ValueError("encoder and decoder must be given together (or neither)")
    if encoder is not None:
        out = decoder(adain_features(encoder(content), encoder(style), eps=eps))
        if out.shape != content.shape:
            raise ValueError(f"decoder returned shape {out.shape}, expected the content's {content.shape}")
    else:
        bands_c = laplacian_stack(content, levels=levels)
        bands_s = laplacian_stack(style, levels=levels)
        out = sum(adain_features(c, s, eps=eps) for c, s in zip(bands_c, bands_s))
    return jnp.clip(out, 0.0, 1.0)
