"""The method registry: ours and the eleven baselines, each one entry of data.

A ``Method`` says what it may update (``updates``), what a batch must carry for it
(``requires``), which BatchNorm mode it adapts in, and its objective: a pure function of
``LossInputs`` returning ``(loss, logs)``. ``adapt.make_adapt_step`` turns any entry into
one jit-compiled step. Adding a method is adding an entry to ``METHODS``.

Every objective reduces over the batch with the batch's ``weights`` (0 for the padding of a
scene's last partial batch), so a padded sample never moves the parameters.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp

from pcal_jax import losses
from pcal_jax.adapt import AdaptConfig, make_views, scene_size_flags

Array = jax.Array

__all__ = ["LossInputs", "Method", "METHODS", "get_method"]


class LossInputs(NamedTuple):
    """What an objective sees (built by ``adapt.make_adapt_step`` inside the gradient).

    batch: dict with ``images`` (B, H, W, 3), ``weights`` (B,) and the method's requirements.
    key: PRNG key of this step.
    predict: batched network ``(N, H, W, 3) -> (N, H, W)`` with the parameters being adapted;
      ``predict(images, features=True) -> (depth, features (N, H, W, C))``.
    predict_ref: the frozen source network, batched, under stop-gradient.
    config: the ``AdaptConfig``.
    """

    batch: Mapping[str, Array]
    key: Array
    predict: Callable
    predict_ref: Callable
    config: AdaptConfig


Objective = Callable[[LossInputs], Tuple[Array, Dict[str, Array]]]


@dataclasses.dataclass(frozen=True)
class Method:
    """One adaptation method.

    name: registry id (the ``method_id`` column of the paper's tables); label: the paper's name.
    updates: "all" parameters, "bn_affine" (BatchNorm scale/bias), "bn_stats" (running
      statistics only, no gradient) or "none".
    objective: ``LossInputs -> (loss, logs)``; None for methods without a loss.
    requires: batch keys beyond images/weights ("depths", "source_images", "source_depths").
    bn_mode: BatchNorm mode while adapting ("eval": source statistics, the official code).
    oracle: uses target ground truth (an upper bound, never "best" in a table).
    """

    name: str
    label: str
    updates: str
    objective: Optional[Objective]
    requires: Tuple[str, ...] = ()
    bn_mode: str = "eval"
    oracle: bool = False
    description: str = ""

    def __post_init__(self):
        if self.updates not in ("all", "bn_affine", "bn_stats", "none"):
            raise ValueError(f"unknown updates {self.updates!r}")
        if (self.objective is None) != (self.updates in ("bn_stats", "none")):
            raise ValueError(f"{self.name}: an objective is needed exactly when gradients update parameters")


def _weighted_mean(values: Array, weights: Array) -> Array:
    """Mean of per-image values (B,) with sample weights (B,); 0 when all weights are 0."""
    total = jnp.sum(weights)
    return jnp.sum(values * weights) / jnp.where(total > 0, total, 1.0)


def _single(predict: Callable) -> Callable:
    """Unbatched view ``(H, W, 3) -> (H, W)`` of a batched predictor (vmap re-batches it)."""
    return lambda image: predict(image[None])[0]


# --------------------------------------------------------------------------------------
# Ours (Eqs. 1-3) — also tent's objective.
# --------------------------------------------------------------------------------------


def ours_objective(x: LossInputs) -> Tuple[Array, Dict[str, Array]]:
    """Stretch (Eq. 1) + Chamfer (Eq. 2) + normal (Eq. 3) losses on the augmentation batch.

    The network predicts D̂ on the B images; each image gets N_aug synthetic views built from
    D̂ under stop-gradient (pose warps, or stretches for small/large scenes —
    ``adapt.make_views``); the network predicts every view (one batched forward of B·N_aug);
    Chamfer and normal terms compare D̂ moved into each view with the view's prediction, the
    stretch term compares D̂ with the frozen reference network's stretched predictions.
    """
    cfg = x.config
    images, weights = x.batch["images"], x.batch["weights"]
    b, h, w, _ = images.shape
    n = cfg.num_views
    if n < 1:
        raise ValueError("ours needs at least one synthetic view per image (num_views >= 1)")
    depth = x.predict(images)
    key_views, key_points = jax.random.split(x.key)
    views = jax.vmap(make_views, in_axes=(0, 0, 0, None))(
        jax.random.split(key_views, b), images, jax.lax.stop_gradient(depth), cfg
    )
    view_depth = x.predict(views.images.reshape(b * n, h, w, 3)).reshape(b, n, h, w)
    if cfg.align_view_scale:
        ratio = jax.vmap(jax.vmap(losses.view_scale_ratio))(view_depth, views.splat_depth, views.valid)
        view_depth = view_depth / ratio[..., None, None]

    def per_image(key, d, vd, valid, rotation, translation):
        # One draw of D̂'s points and normals serves all of the image's views.
        return losses.chamfer_normal_loss_views(
            key, d, vd, valid, rotation, translation,
            num_points=cfg.num_points, num_neighbors=cfg.num_neighbors, max_sq_dist=cfg.max_sq_dist,
            chunk=cfg.knn_chunk, scale_invariant=cfg.scale_invariant_geometry,
        )

    chamfer, normal = jax.vmap(per_image)(
        jax.random.split(key_points, b), depth, view_depth, views.valid, views.rotation, views.translation
    )
    reference = _single(x.predict_ref)

    def stretch_terms():
        return jax.vmap(
            lambda d, image: losses.stretch_loss(
                d, image, reference,
                delta_low=cfg.delta_low, delta_high=cfg.delta_high, sigma=cfg.sigma,
                log_thresholds=cfg.log_thresholds, log_low=cfg.log_low, log_high=cfg.log_high,
            )
        )(depth, images)

    # The stretch loss is 0 unless an image's scene is small or large; the 2 reference
    # forwards per image it needs are skipped for the whole batch when none is (an unbatched
    # cond: the batch decides together, so no operand is broadcast per image).
    small, large = jax.vmap(lambda d: scene_size_flags(d, cfg))(depth)
    stretch = jax.lax.cond(jnp.any((small | large) & (weights > 0)), stretch_terms, lambda: jnp.zeros((b,), depth.dtype))
    per_image = (
        cfg.stretch_weight * stretch
        + cfg.chamfer_weight * chamfer.mean(axis=1)
        + cfg.normal_weight * normal.mean(axis=1)
    )
    logs = {
        "stretch": _weighted_mean(stretch, weights),
        "chamfer": _weighted_mean(chamfer.mean(axis=1), weights),
        "normal": _weighted_mean(normal.mean(axis=1), weights),
        "stretch_views": jnp.mean(views.is_stretch.astype(jnp.float32)),
    }
    return _weighted_mean(per_image, weights), logs


# --------------------------------------------------------------------------------------
# Baselines (supplementary §B.1.2).
# --------------------------------------------------------------------------------------


def _per_image(x: LossInputs, fn: Callable, *extra_keys: str) -> Tuple[Array, Dict[str, Array]]:
    """Weighted mean over the batch of ``fn(depth, image, *extras)`` per image."""
    images, weights = x.batch["images"], x.batch["weights"]
    depth = x.predict(images)
    extras = [x.batch[k] for k in extra_keys]
    values = jax.vmap(fn)(depth, images, *extras)
    return _weighted_mean(values, weights), {}


def flip_objective(x: LossInputs):
    """Eq. 4: consistency of D̂ with the flipped prediction of the flipped image."""
    return _per_image(x, lambda d, im: losses.flip_loss(d, im, _single(x.predict)))


def mask_objective(x: LossInputs):
    """Eq. 5: consistency of D̂ with the prediction of the image with random patches masked."""
    cfg = x.config
    keys = jax.random.split(x.key, x.batch["images"].shape[0])
    images, weights = x.batch["images"], x.batch["weights"]
    depth = x.predict(images)
    values = jax.vmap(
        lambda k, d, im: losses.mask_loss(
            k, d, im, _single(x.predict), grid=cfg.mask_grid, drop_fraction=cfg.mask_drop_fraction
        )
    )(keys, depth, images)
    return _weighted_mean(values, weights), {}


def photometric_objective(x: LossInputs):
    """Eq. 6: photometric consistency between each image and its synthetic views."""
    cfg = x.config
    images, weights = x.batch["images"], x.batch["weights"]
    b, h, w, _ = images.shape
    n = cfg.num_views
    depth = x.predict(images)
    # Photometric consistency needs rigid views (a stretch is not a camera motion): disable
    # the small/large-scene switch to stretch views.
    rigid = cfg.replace(delta_low=-1.0, delta_high=float("inf"), log_thresholds=False)
    views = jax.vmap(make_views, in_axes=(0, 0, 0, None))(
        jax.random.split(x.key, b), images, jax.lax.stop_gradient(depth), rigid
    )
    view_depth = x.predict(views.images.reshape(b * n, h, w, 3)).reshape(b, n, h, w)
    per_view = jax.vmap(losses.photometric_loss, in_axes=(0, None, 0, 0, 0, 0))
    values = jax.vmap(per_view)(view_depth, images, views.images, views.valid, views.rotation, views.translation)
    return _weighted_mean(values.mean(axis=1), weights), {}


def pseudo_label_objective(x: LossInputs):
    """Eq. 7: regress D̂ to the mean of K yaw-rotated predictions (stop-gradient target)."""
    k = x.config.pseudo_label_rotations
    return _per_image(x, lambda d, im: losses.pseudo_label_loss(d, im, _single(x.predict), num_rotations=k))


def _uda(x: LossInputs, loss_fn: Callable, *, features: bool = False):
    """Weighted batch mean of a UDA loss ``loss_fn(out, target_image, src_image, src_depth, predict)``."""
    b = x.batch
    if features:
        depth, feats = x.predict(b["images"], features=True)
        first, single = feats, _single_features(x.predict)
    else:
        first, single = x.predict(b["images"]), _single(x.predict)
    values = jax.vmap(lambda out, image, src_image, src_depth: loss_fn(out, image, src_image, src_depth, single))(
        first, b["images"], b["source_images"], b["source_depths"]
    )
    return _weighted_mean(values, b["weights"]), {}


def _single_features(predict: Callable) -> Callable:
    def f(image):
        depth, features = predict(image[None], features=True)
        return depth[0], features[0]

    return f


def t2net_objective(x: LossInputs):
    """Eq. 8: supervised loss on source images translated to the target style."""
    return _uda(x, losses.t2net_loss)


def crdoco_objective(x: LossInputs):
    """Eq. 9: supervised translated source + cross-domain output consistency."""
    return _uda(x, losses.crdoco_loss)


def feature_consistency_objective(x: LossInputs):
    """Eq. 10: supervised translated source + consistency of decoder features across styles."""
    return _uda(x, losses.feature_consistency_loss, features=True)


def gt_objective(x: LossInputs):
    """Eq. 11 (oracle): masked RMSE to the target ground truth."""
    return _per_image(x, lambda d, im, gt: losses.gt_loss(d, gt), "depths")


_SOURCE = ("source_images", "source_depths")

METHODS: Dict[str, Method] = {
    m.name: m
    for m in [
        Method("no_adaptation", "No Adaptation", "none", None, description="the source network as is"),
        Method("bn_stats", "Schneider et al.", "bn_stats", None, bn_mode="train",
               description="replace BatchNorm running statistics with target statistics"),
        Method("tent", "Tent", "bn_affine", ours_objective, description="BatchNorm scale/bias trained on our objective"),
        Method("flip", "Flip Consistency", "all", flip_objective),
        Method("mask", "Mask Consistency", "all", mask_objective),
        Method("photometric", "Photometric Consistency", "all", photometric_objective),
        Method("pseudo_label", "Pseudo Labelling", "all", pseudo_label_objective),
        Method("t2net", "Vanilla T²Net", "all", t2net_objective, requires=_SOURCE),
        Method("crdoco", "CrDoCo", "all", crdoco_objective, requires=_SOURCE),
        Method("feature_consistency", "Feature Consistency", "all", feature_consistency_objective, requires=_SOURCE),
        Method("gt_training", "Ground-Truth Training", "all", gt_objective, requires=("depths",), oracle=True),
        Method("ours", "Ours", "all", ours_objective, description="stretch + Chamfer + normal losses"),
    ]
}


def get_method(name: str) -> Method:
    """The registry entry ``name``; a clear error lists the valid ids."""
    if name not in METHODS:
        raise KeyError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    return METHODS[name]
