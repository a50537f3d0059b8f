"""Global retrieval: which map views look like the query (the paper's NetVLAD, replaced).

NetVLAD's weights cannot be downloaded here, so retrieval is classical: a small grey
thumbnail of each panorama, zero-mean and unit-norm, correlated with the query's over every
yaw shift at once with an FFT along the longitude (a circular cross-correlation). The score
of a view is its best correlation over shifts, so it does not depend on the query's yaw.
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

__all__ = ["thumbnail_descriptor", "yaw_correlation", "top_translations"]

_GREY = np.array([0.299, 0.587, 0.114], np.float32)


def thumbnail_descriptor(images: Array, height: int, width: int) -> Array:
    """Grey, zero-mean, unit-norm thumbnails (..., height, width) of images (..., H, W, 3).

    Area average over blocks; H and W must be multiples of ``height`` and ``width``.
    """
    images = jnp.asarray(images)
    if images.ndim < 3 or images.shape[-1] != 3:
        raise ValueError(f"thumbnail_descriptor: images must be (..., H, W, 3), got shape {images.shape}")
    *lead, h, w, _ = images.shape
    if h % height or w % width:
        raise ValueError(f"thumbnail_descriptor: image {h}x{w} is not a multiple of the thumbnail {height}x{width}")
    grey = images @ _GREY
    grey = grey.reshape(*lead, height, h // height, width, w // width).mean(axis=(-3, -1))
    grey = grey - grey.mean(axis=(-2, -1), keepdims=True)
    norm = jnp.sqrt(jnp.sum(grey * grey, axis=(-2, -1), keepdims=True))
    return grey / jnp.maximum(norm, 1e-8)  # a uniform image stays 0 (scores 0 against everything)


@jax.jit
def yaw_correlation(query: Array, views: Array) -> Tuple[Array, Array]:
    """Normalised correlation of a query thumbnail with each view's at every yaw shift.

    Args:
      query: (h, w) descriptor; views: (N, h, w) descriptors (:func:`thumbnail_descriptor`).

    Returns:
      ``(scores (N,), shifts (N,))``: each view's best correlation over the w circular
      shifts (in [−1, 1]) and that shift s ∈ [−w/2, w/2): ``query[:, x] ≈ view[:, x − s]``.
    """
    spectrum = jnp.fft.rfft(query, axis=-1)[None] * jnp.conj(jnp.fft.rfft(views, axis=-1))
    correlation = jnp.fft.irfft(spectrum.sum(axis=-2), n=query.shape[-1], axis=-1)  # (N, w)
    best = jnp.argmax(correlation, axis=-1)
    width = query.shape[-1]
    shift = jnp.where(best >= width // 2, best - width, best)
    return jnp.max(correlation, axis=-1), shift


def top_translations(scores: np.ndarray, shifts: np.ndarray, num_yaws: int, k: int) -> np.ndarray:
    """The ``k`` best map translations, each with its yaw closest to the query's.

    Args:
      scores, shifts: (N_t · N_r,) from :func:`yaw_correlation`, views translation-major.
      num_yaws: N_r.

    Returns:
      (min(k, N_t),) indices of views, best first: for each of the k translations with the
      highest score over their rotations, the rotation whose best shift is smallest (the
      view most aligned with the query, so local features see the same distortion).
    """
    scores = np.asarray(scores).reshape(-1, num_yaws)
    shifts = np.abs(np.asarray(shifts)).reshape(-1, num_yaws)
    order = np.argsort(-scores.max(axis=1), kind="stable")[: min(k, len(scores))]
    return order * num_yaws + np.argmin(shifts[order], axis=1)
