"""The stretch loss (Eq. 1): agree with a frozen network that sees the scene at its training scale."""

from __future__ import annotations

from typing import Optional, Tuple

import jax
import jax.numpy as jnp

from pcal_jax import stretch
from pcal_jax.losses.common import Array, Predict, check_depth, check_image, masked_rmse, predict_depths
from pcal_jax.stretch import SceneSize, SceneSizeRule


def stretch_targets(
    depth: Array,
    image: Array,
    predict_ref: Predict,
    *,
    rule: SceneSizeRule = SceneSizeRule(),
    size: Optional[SceneSize] = None,
) -> Tuple[Array, Array, Array]:
    """Targets of the stretch loss (Eq. 1), with the stretch factors chosen in-graph.

    ``stretch.scene_size(depth, rule)`` decides: a small scene uses ``k ∈ {1/σ, 1/σ²}``
    (stretched out so it looks as large as the training rooms), a large one ``k ∈ {σ, σ²}``;
    otherwise the loss is inactive. For each k the target is ``T_k = S^{1/k}(F_ref(S^k(I)))``:
    the frozen reference network's depth of the stretched image, un-stretched with the exact
    range correction. The selection is a ``jnp.where`` on traced values, so a vmapped batch
    picks k per sample; when inactive the targets are 0 and invalid.

    The reference network always runs here (2 forwards): under vmap a ``lax.cond`` would run
    both branches anyway, after broadcasting every operand to the batch — the reference
    network's weights too, which turns its convolutions into per-example grouped ones. A
    caller that wants to skip it for a whole batch wraps the batched call in one cond.

    Stop-gradient: the selection and the targets (a frozen network's output plays a label).

    Args:
      depth: (H, W) current prediction D̂ on ``image``.
      image: (H, W, 3) the image I.
      predict_ref: frozen reference network, (H, W, 3) -> (H, W).
      rule: Eq. 1's thresholds and σ.
      size: the image's ``stretch.scene_size(depth, rule)`` when the caller has it already.

    Returns:
      ``(targets (2, H, W), valid (2, H, W) bool, active ())`` with ``active`` 1.0 when a
      stretch applies and 0.0 otherwise.
    """
    check_depth("depth", depth)
    check_image("image", image, depth.shape)
    size = stretch.scene_size(depth, rule) if size is None else size
    active = size.small | size.large
    ks = stretch.loss_factors(size, rule.sigma)
    stretched = jax.vmap(lambda k: stretch.stretch_image(image, k))(ks)
    ref = predict_depths(predict_ref, stretched, "predict_ref")
    targets = jax.vmap(lambda d, k: stretch.stretch_depth(d, 1.0 / k))(ref, ks)
    targets = jax.lax.stop_gradient(jnp.where(active, targets, 0.0))
    valid = (targets > 0) & (depth > 0)[None] & active
    return targets, valid, active.astype(depth.dtype)


def stretch_loss(
    depth: Array,
    image: Array,
    predict_ref: Predict,
    *,
    rule: SceneSizeRule = SceneSizeRule(),
    size: Optional[SceneSize] = None,
) -> Array:
    """Stretch loss (Eq. 1): ``L = a · ½ Σ_{k ∈ K} ‖D̂ − S^{1/k}(F_ref(S^k(I)))‖₂``.

    K and the activity ``a ∈ {0, 1}`` come from ``stretch_targets`` (same arguments); the
    loss is exactly 0 for scenes ``rule`` calls neither small nor large. ‖·‖₂ is the masked
    RMSE over the pixels valid in both D̂ and the target. Gradient flows through ``depth``.

    Args:
      depth: (H, W) current prediction D̂ on ``image`` (gradient flows).
      image: (H, W, 3) the image I.
      predict_ref: frozen reference network, (H, W, 3) -> (H, W).
      rule: Eq. 1's thresholds and σ.
      size: the image's ``stretch.scene_size(depth, rule)`` when the caller has it already.

    Returns:
      () scalar.
    """
    targets, valid, active = stretch_targets(depth, image, predict_ref, rule=rule, size=size)
    per_k = jax.vmap(masked_rmse, in_axes=(None, 0, 0))(depth, targets, valid)
    return active * jnp.mean(per_k)
