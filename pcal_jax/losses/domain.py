"""Domain-adaptation baselines with source-domain pairs (supplementary Eqs. 8–10): T²Net, CrDoCo,
feature consistency. F_style is ``style.adain`` unless the caller passes its own ``style_fn``."""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from pcal_jax import style
from pcal_jax.losses.common import Array, Predict, check_depth, check_image, depth_of, masked_mean, masked_rmse, predict_depths


# The arguments the three losses share, documented once and spliced into each docstring.
_SOURCE_PAIR_DOC = """      image: (H, W, 3) target-domain image I_t.
      source_image: (H_s, W_s, 3) source-domain image I_s (labelled).
      source_depth: (H_s, W_s) its ground-truth range D_s (0 = invalid).
"""
_STYLE_FN_DOC = """      style_fn: F_style(content, style) -> content-shaped image; ``style.adain`` when None.
"""


def _pair_doc(fn):
    fn.__doc__ = fn.__doc__.replace("      <source pair>\n", _SOURCE_PAIR_DOC).replace("      <style_fn>\n", _STYLE_FN_DOC)
    return fn


def _stylise(style_fn, content, style_image):
    return style.adain(content, style_image) if style_fn is None else style_fn(content, style_image)


def _check_source(source_image: Array, source_depth: Array) -> None:
    check_depth("source_depth", source_depth)
    check_image("source_image", source_image, source_depth.shape)


def _edge_aware_smoothness(depth: Array, image: Array) -> Array:
    """Mean ``|∂ d̃| · exp(−|∂ I|)`` in x (periodic) and y, with d̃ = D / mean(D)."""
    valid = depth > 0
    mean = masked_mean(depth, valid)
    scaled = depth / jnp.where(mean > 0, mean, 1.0)
    dx = scaled - jnp.roll(scaled, -1, axis=1)
    dy = scaled[1:] - scaled[:-1]
    wx = jnp.exp(-jnp.mean(jnp.abs(image - jnp.roll(image, -1, axis=1)), axis=-1))
    wy = jnp.exp(-jnp.mean(jnp.abs(image[1:] - image[:-1]), axis=-1))
    vx = valid & jnp.roll(valid, -1, axis=1)
    vy = valid[1:] & valid[:-1]
    return masked_mean(jnp.abs(dx) * wx, vx) + masked_mean(jnp.abs(dy) * wy, vy)


@_pair_doc
def t2net_loss(
    depth: Array,
    image: Array,
    source_image: Array,
    source_depth: Array,
    predict: Predict,
    *,
    smooth_weight: float = 0.01,
    style_fn: Optional[Callable[[Array, Array], Array]] = None,
) -> Array:
    """T2Net (Eq. 8): translate labelled source images to the target style and supervise.

    ``L = ‖F(F_style(I_s; I_t)) − D_s‖₂ + λ · smooth(D̂, I_t)``, where F_style(I_s; I_t) has
    I_s's content and I_t's statistics, ‖·‖₂ is the masked RMSE on D_s > 0 and ``smooth``
    is T2Net's edge-aware smoothness of the target prediction,
    ``mean |∂(D̂ / mean D̂)| · exp(−|∂ I_t|)`` over x (periodic) and y, λ = ``smooth_weight``.
    T2Net's GAN and reconstruction terms train its translator; F_style here has no
    parameters, so they vanish. No stop-gradient: both terms train the network.

    Args:
      depth: (H, W) prediction D̂ = F(I_t) (gradient flows, smoothness term).
      <source pair>
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      <style_fn>
      smooth_weight: λ.

    Returns:
      () scalar.
    """
    check_depth("depth", depth)
    check_image("image", image, depth.shape)
    _check_source(source_image, source_depth)
    translated = _stylise(style_fn, source_image, image)
    pred_source = depth_of(predict(translated), source_depth.shape, "predict")
    supervised = masked_rmse(pred_source, source_depth, source_depth > 0)
    return supervised + smooth_weight * _edge_aware_smoothness(depth, image)


@_pair_doc
def crdoco_loss(
    depth: Array,
    image: Array,
    source_image: Array,
    source_depth: Array,
    predict: Predict,
    *,
    consistency_weight: float = 1.0,
    style_fn: Optional[Callable[[Array, Array], Array]] = None,
) -> Array:
    """CrDoCo (Eq. 9): supervised translated source plus cross-domain output consistency.

    ``L = ‖F(F_style(I_s; I_t)) − D_s‖₂ + λ ‖D̂ − F(F_style(I_t; I_s))‖₂``: the target
    image and its translation to the source style must give the same depth (CrDoCo's
    pixel-wise cross-domain consistency). Both consistency branches get gradients (the
    consistency is symmetric in CrDoCo; neither branch is a label). ‖·‖₂: masked RMSE (on
    D_s > 0, resp. pixels valid in both); λ = ``consistency_weight``. When I_s and I_t have
    the same size the two extra network calls are batched into one.

    Args:
      depth: (H, W) prediction D̂ = F(I_t) (gradient flows).
      <source pair>
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      <style_fn>
      consistency_weight: λ.

    Returns:
      () scalar.
    """
    check_depth("depth", depth)
    check_image("image", image, depth.shape)
    _check_source(source_image, source_depth)
    to_target = _stylise(style_fn, source_image, image)
    to_source = _stylise(style_fn, image, source_image)
    if to_target.shape == to_source.shape:
        preds = predict_depths(predict, jnp.stack([to_target, to_source]), "predict")
        pred_source, pred_target = preds[0], preds[1]
    else:
        pred_source = depth_of(predict(to_target), source_depth.shape, "predict")
        pred_target = depth_of(predict(to_source), depth.shape, "predict")
    supervised = masked_rmse(pred_source, source_depth, source_depth > 0)
    consistency = masked_rmse(depth, pred_target, (depth > 0) & (pred_target > 0))
    return supervised + consistency_weight * consistency


def _check_pair(output) -> None:
    if not (isinstance(output, (tuple, list)) and len(output) == 2):
        raise TypeError("feature_consistency_loss needs predict to return a (depth, features) pair")


@_pair_doc
def feature_consistency_loss(
    features: Array,
    image: Array,
    source_image: Array,
    source_depth: Array,
    predict: Predict,
    *,
    consistency_weight: float = 1.0,
    style_fn: Optional[Callable[[Array, Array], Array]] = None,
) -> Array:
    """Feature consistency (Eq. 10): supervised translated source plus feature agreement.

    ``L = ‖F(F_style(I_s; I_t)) − D_s‖₂ + λ · mean (φ(I_t) − φ(F_style(I_t; I_s)))²`` with φ
    the network's features: the representation of a target image should not change when
    its style is moved to the source domain (domain-invariant features). The feature
    term is a plain mean squared difference over all positions and channels. No
    stop-gradient: both feature maps come from the trained network and neither is a
    label. ``predict`` must return ``(depth, features)`` here.

    Args:
      features: (h, w, C) features φ(I_t) of the network on the target image (gradient flows).
      <source pair>
      predict: the network, (H, W, 3) -> (depth (H, W), features (h, w, C)).
      <style_fn>
      consistency_weight: λ.

    Returns:
      () scalar.
    """
    check_image("image", image)
    _check_source(source_image, source_depth)
    to_target = _stylise(style_fn, source_image, image)
    to_source = _stylise(style_fn, image, source_image)
    if to_target.shape == to_source.shape:
        # One batched network call for both translated images.
        stacked = jax.vmap(predict)(jnp.stack([to_target, to_source]))
        _check_pair(stacked)
        pred_source, translated_features = stacked[0][0], stacked[1][1]
    else:
        out_source, out_target = predict(to_target), predict(to_source)
        _check_pair(out_source)
        _check_pair(out_target)
        pred_source, translated_features = out_source[0], out_target[1]
    if pred_source.shape != source_depth.shape:
        raise ValueError(f"predict returned depth of shape {pred_source.shape}, expected {source_depth.shape}")
    if translated_features.shape != features.shape:
        raise ValueError(
            f"features have shape {features.shape} but predict returned features of shape {translated_features.shape}"
        )
    supervised = masked_rmse(pred_source, source_depth, source_depth > 0)
    diff = features - translated_features
    return supervised + consistency_weight * jnp.mean(diff * diff)
