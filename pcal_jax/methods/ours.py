"""Ours (Eqs. 1–3): stretch + Chamfer + normal losses on the augmentation batch — also tent's objective."""

from __future__ import annotations

import dataclasses
from typing import Dict, Tuple

import jax
import jax.numpy as jnp

from pcal_jax import losses, stretch, views
from pcal_jax.methods.base import Array, LossInputs, single, weighted_mean


@dataclasses.dataclass(frozen=True)
class OursParams:
    """Weights of the three terms (the official config: 1 each; its Chamfer and normal
    functions multiply by 2 inside, which these weights do not)."""

    stretch_weight: float = 1.0
    chamfer_weight: float = 1.0
    normal_weight: float = 1.0


def ours_objective(x: LossInputs) -> Tuple[Array, Dict[str, Array]]:
    """Stretch (Eq. 1) + Chamfer (Eq. 2) + normal (Eq. 3) losses on the augmentation batch.

    The network predicts D̂ on the B images; Eq. 1's rule judges each image once
    (``stretch.scene_size``), and that one decision picks its N_aug synthetic views (pose
    warps, or stretches for small/large scenes; ``views.make_views``, from D̂ under
    stop-gradient) and switches its stretch term; the network predicts every view (one
    batched forward of B·N_aug); Chamfer and normal terms compare D̂ moved into each view
    with the view's prediction, the stretch term compares D̂ with the frozen reference
    network's stretched predictions.
    """
    cfg, hp = x.config, x.params
    images, weights = x.batch["images"], x.batch["weights"]
    b, h, w, _ = images.shape
    n = cfg.views.num_views
    if n < 1:
        raise ValueError("ours needs at least one synthetic view per image (views.num_views >= 1)")
    depth = x.predict(images)
    size = jax.vmap(lambda d: stretch.scene_size(d, cfg.scene_size))(depth)
    key_views, key_points = jax.random.split(x.key)
    image_views = jax.vmap(lambda k, im, d, s: views.make_views(k, im, d, cfg.views, cfg.scene_size, size=s))(
        jax.random.split(key_views, b), images, jax.lax.stop_gradient(depth), size
    )
    view_depth = x.predict(image_views.images.reshape(b * n, h, w, 3)).reshape(b, n, h, w)
    # One draw of D̂'s points and normals serves all of an image's views.
    terms = jax.vmap(lambda k, d, vd, vv, r, t: losses.chamfer_normal_loss(k, d, vd, vv, r, t, options=cfg.geometry))(
        jax.random.split(key_points, b), depth, view_depth, image_views.valid, image_views.rotation,
        image_views.translation,
    )
    reference = single(x.predict_ref)

    def stretch_terms():
        return jax.vmap(lambda d, image, s: losses.stretch_loss(d, image, reference, rule=cfg.scene_size, size=s))(
            depth, images, size)

    # The stretch loss is 0 unless an image's scene is small or large; the 2 reference
    # forwards per image it needs are skipped for the whole batch when none is (an unbatched
    # cond: the batch decides together, so no operand is broadcast per image).
    needed = jnp.any((size.small | size.large) & (weights > 0))
    stretch_values = jax.lax.cond(needed, stretch_terms, lambda: jnp.zeros((b,), depth.dtype))
    chamfer, normal = terms.chamfer.mean(axis=1), terms.normal.mean(axis=1)
    per_image = hp.stretch_weight * stretch_values + hp.chamfer_weight * chamfer + hp.normal_weight * normal
    logs = {
        "stretch": weighted_mean(stretch_values, weights),
        "chamfer": weighted_mean(chamfer, weights),
        "normal": weighted_mean(normal, weights),
        "stretch_views": jnp.mean(image_views.is_stretch.astype(jnp.float32)),
    }
    return weighted_mean(per_image, weights), logs
