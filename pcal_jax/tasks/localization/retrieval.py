"""Global retrieval: which map views look like the query (the paper's NetVLAD, replaced).

NetVLAD's weights cannot be downloaded here. Two offline descriptors, both correlated with
the query's over every yaw shift at once with an FFT along the longitude (a circular
cross-correlation); a view's score is its best correlation over shifts, so it does not
depend on the query's yaw:

- ``"thumbnail"``: a small grey thumbnail (16×32), zero-mean and unit-norm (classical);
- ``"network"``: the depth network's own encoder features — the bottleneck of the (frozen,
  source) UNet, (H/16, W/16, C) for a map-size view, average-pooled over latitude blocks
  and unit-norm (:func:`make_network_descriptor`).

Which ranks first the map translation nearest the query more often, measured on validation
rooms of the benchmark's target domains (3 per domain, seeds 1000–1002, 180 queries within
3 m, the shipped source network 8038f10e; ``python -m experiments.localization
--compare-retrieval --rooms 3``): the thumbnail, top-1 0.49 vs 0.24 with ground-truth-depth
maps (top-5 0.74 vs 0.56) and 0.19 vs 0.09 with the source network's depth (top-5 0.52 vs
0.31); it wins in both domains. So ``"thumbnail"`` is ``LocalizationConfig.retrieval``'s
default and ``"network"`` stays selectable. The network's features are dominated by their
yaw-invariant mean, so their best shift (hence the candidate's yaw) is also less reliable.
"""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import validate

Array = jax.Array

__all__ = ["DESCRIPTORS", "thumbnail_descriptor", "make_network_descriptor", "yaw_correlation", "top_translations"]

DESCRIPTORS = ("thumbnail", "network")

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


def make_network_descriptor(model, variables, *, rows: int = 2):
    """The depth network's own global descriptor: ``describe(images (N, H, W, 3)) -> (N, rows, w, C)``.

    The UNet's bottleneck output (its deepest encoder features, (N, H/2^L, W/2^L, C) with L
    the number of levels) in eval mode, average-pooled over latitude into ``rows`` bands and
    scaled to unit norm per image, so :func:`yaw_correlation` gives a cosine similarity at
    each yaw shift of w = W/2^L columns. Only the encoder runs: the decoder's outputs are
    unused, so XLA drops them. ``variables``: ``{"params", "batch_stats"}`` (e.g. the source
    network); the images' size must suit the model (a multiple of 2^L).
    """
    validate.number("make_network_descriptor: rows", rows, integer=True, positive=True)
    variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}

    @jax.jit
    def describe(images: Array) -> Array:
        _, state = model.apply(variables, images, train=False,
                               capture_intermediates=lambda module, _: module.name == "bottleneck")
        features = state["intermediates"]["bottleneck"]["__call__"][0]  # (N, h, w, C)
        n, h, w, c = features.shape
        if h % rows:
            raise ValueError(f"make_network_descriptor: rows = {rows} must divide the bottleneck's {h} rows")
        pooled = features.reshape(n, rows, h // rows, w, c).mean(axis=2)
        norm = jnp.sqrt(jnp.sum(pooled * pooled, axis=(1, 2, 3), keepdims=True))
        return pooled / jnp.maximum(norm, 1e-8)

    return describe


@jax.jit
def yaw_correlation(query: Array, views: Array) -> Tuple[Array, Array]:
    """Normalised correlation of a query descriptor with each view's at every yaw shift.

    Args:
      query: (h, w) or (h, w, C) descriptor; views: (N, h, w) or (N, h, w, C) descriptors
        (:func:`thumbnail_descriptor`, :func:`make_network_descriptor`): the longitude is
        the axis of length w; rows and channels are summed over.

    Returns:
      ``(scores (N,), shifts (N,))``: each view's best correlation over the w circular
      shifts (in [−1, 1]) and that shift s ∈ [−w/2, w/2): ``query[:, x] ≈ view[:, x − s]``.
    """
    if query.ndim == 2:
        query, views = query[..., None], views[..., None]
    if query.ndim != 3 or views.ndim != 4 or views.shape[1:] != query.shape:
        raise ValueError(f"yaw_correlation: query (h, w[, C]) and views (N, h, w[, C]) of the same shape expected, "
                         f"got {query.shape} and {views.shape}")
    spectrum = jnp.fft.rfft(query, axis=1)[None] * jnp.conj(jnp.fft.rfft(views, axis=2))  # (N, h, w//2+1, C)
    correlation = jnp.fft.irfft(spectrum.sum(axis=(1, 3)), n=query.shape[1], axis=-1)  # (N, w)
    best = jnp.argmax(correlation, axis=-1)
    width = query.shape[1]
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
