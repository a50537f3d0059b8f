"""Consistency baselines (supplementary Eqs. 4–7): flip, mask, photometric, pseudo-labelling."""

from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp

from pcal_jax import sphere, warp
from pcal_jax.losses.common import (Array, Predict, check_depth, check_image, check_mask, check_pose, depth_of,
                                    masked_mean, masked_rmse, predict_depths)


def flip_loss(depth: Array, image: Array, predict: Predict) -> Array:
    """Flip consistency (Eq. 4): ``L = ‖D̂ − flip(F(flip(I)))‖₂``.

    ``flip`` is the exact horizontal mirror (u ↦ −u). Both branches are the same network
    and neither is more reliable, so gradients flow through both (no stop-gradient).
    ‖·‖₂: masked RMSE over pixels valid (> 0) in both.

    Args:
      depth: (H, W) prediction D̂ = F(I) (gradient flows).
      image: (H, W, 3) the image I.
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].

    Returns:
      () scalar.
    """
    check_depth("depth", depth)
    check_image("image", image, depth.shape)
    mirrored = sphere.flip(depth_of(predict(sphere.flip(image)), depth.shape, "predict"))
    return masked_rmse(depth, mirrored, (depth > 0) & (mirrored > 0))


def drop_patches(
    key: Array, image: Array, *, grid: Tuple[int, int] = (4, 8), drop_fraction: float = 0.1
) -> Tuple[Array, Array]:
    """Zero a random ``round(drop_fraction · N_h · N_w)`` of the N_h × N_w patches of an image.

    The image is split into ``grid = (N_h, N_w)`` near-equal patches (row y belongs to patch
    row ``⌊y N_h / H⌋``, likewise for columns), and exactly that many distinct patches are
    drawn uniformly.

    Args:
      key: PRNG key.
      image: (H, W, C) image.
      grid: (N_h, N_w) patch grid (static).
      drop_fraction: fraction of patches dropped (static).

    Returns:
      ``(masked image (H, W, C), keep (H, W) bool)``.
    """
    if image.ndim != 3:
        raise ValueError(f"image must be (H, W, C), got shape {image.shape}")
    height, width = image.shape[:2]
    n_h, n_w = grid
    if not (1 <= n_h <= height and 1 <= n_w <= width):
        raise ValueError(f"grid {grid} must have between 1 and (H, W) = {(height, width)} patches per axis")
    if not 0.0 <= drop_fraction <= 1.0:
        raise ValueError(f"drop_fraction must be in [0, 1], got {drop_fraction}")
    num_patches = n_h * n_w
    num_drop = int(round(drop_fraction * num_patches))
    dropped = jnp.zeros((num_patches,), bool)
    if num_drop > 0:
        _, chosen = jax.lax.top_k(jax.random.uniform(key, (num_patches,)), num_drop)
        dropped = dropped.at[chosen].set(True)
    rows = (jnp.arange(height) * n_h) // height
    cols = (jnp.arange(width) * n_w) // width
    keep = ~dropped[rows[:, None] * n_w + cols[None, :]]
    return image * keep[..., None].astype(image.dtype), keep


def mask_loss(
    key: Array,
    depth: Array,
    image: Array,
    predict: Predict,
    *,
    grid: Tuple[int, int] = (4, 8),
    drop_fraction: float = 0.1,
    stop_gradient_target: bool = True,
) -> Array:
    """Mask consistency (Eq. 5): ``L = ‖sg(D̂) − F(M ⊙ I)‖₂``.

    M zeroes a random 10 % of the N_h × N_w = 4 × 8 patches, new at every call (``key``);
    see ``drop_patches``. Stop-gradient on D̂ by default: the unmasked prediction sees more
    of the scene and is the teacher (as in masked-image consistency); letting gradients
    through it would also pull the full-image prediction toward the degraded one.
    ‖·‖₂: masked RMSE over all pixels valid (> 0) in both, masked patches included.

    Args:
      key: PRNG key of the patch mask.
      depth: (H, W) prediction D̂ = F(I).
      image: (H, W, 3) the image I.
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      grid: (N_h, N_w) patch grid.
      drop_fraction: fraction of patches dropped.
      stop_gradient_target: treat D̂ as a constant target.

    Returns:
      () scalar.
    """
    check_depth("depth", depth)
    check_image("image", image, depth.shape)
    masked, _ = drop_patches(key, image, grid=grid, drop_fraction=drop_fraction)
    target = jax.lax.stop_gradient(depth) if stop_gradient_target else depth
    pred = depth_of(predict(masked), depth.shape, "predict")
    return masked_rmse(pred, target, (target > 0) & (pred > 0))


def _box3(x: Array) -> Array:
    """3 × 3 mean filter of (H, W, C), periodic in x, edge-clamped in y."""
    padded = jnp.concatenate([x[:, -1:], x, x[:, :1]], axis=1)  # wrap one column each side
    padded = jnp.concatenate([padded[:1], padded, padded[-1:]], axis=0)  # clamp one row
    total = jax.lax.reduce_window(padded, 0.0, jax.lax.add, (3, 3, 1), (1, 1, 1), "VALID")
    return total / 9.0


def _ssim(a: Array, b: Array) -> Array:
    """Per-pixel SSIM (H, W, C) of two images with 3 × 3 windows (the monodepth form)."""
    c1, c2 = 0.01**2, 0.03**2
    mu_a, mu_b = _box3(a), _box3(b)
    var_a = _box3(a * a) - mu_a**2
    var_b = _box3(b * b) - mu_b**2
    cov = _box3(a * b) - mu_a * mu_b
    # Denominator >= c1 · c2 > 0: no guard needed.
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))


def photometric_loss(
    view_depth: Array,
    image: Array,
    view_image: Array,
    view_valid: Array,
    rotation: Array,
    translation: Array,
    *,
    ssim_weight: float = 0.85,
) -> Array:
    """Photometric consistency (Eq. 6) between a synthetic view and the original image.

    The view (``view_image``, forward-splatted from I at pose (R, t)) gets the network's
    depth ``D_warp = F(view_image)``; every view pixel is lifted with D_warp, moved back to
    the source frame (``R q + t``) and the source image I sampled there
    (``warp.backward_warp``), giving Î. The loss is the masked mean of
    ``α (1 − SSIM(I_v, Î)) / 2 + (1 − α) |I_v − Î|`` (channel mean, 3 × 3 SSIM, α =
    ``ssim_weight``) over pixels valid in the view and with D_warp > 0. The view image and
    I are data (the splat is not differentiated, as in the official code's ``no_grad``);
    the gradient reaches the network through D_warp's sampling coordinates.

    Args:
      view_depth: (H, W) prediction D_warp on the synthetic view (gradient flows).
      image: (H, W, 3) the original image I.
      view_image: (H, W, 3) the synthetic view I_v.
      view_valid: (H, W) boolean mask of the view's valid pixels.
      rotation: (3, 3) R of the view pose (any invertible map, as in ``chamfer_normal_loss``).
      translation: (3,) t of the view pose.
      ssim_weight: α.

    Returns:
      () scalar.
    """
    check_depth("view_depth", view_depth)
    check_image("image", image, view_depth.shape)
    check_image("view_image", view_image, view_depth.shape)
    check_mask("view_valid", view_valid, view_depth.shape)
    check_pose(rotation, translation)
    view_image = jax.lax.stop_gradient(view_image)
    recon, recon_valid = warp.backward_warp(jax.lax.stop_gradient(image), view_depth, rotation, translation)
    l1 = jnp.abs(view_image - recon)
    dssim = jnp.clip(0.5 * (1.0 - _ssim(view_image, recon)), 0.0, 1.0)
    error = jnp.mean(ssim_weight * dssim + (1.0 - ssim_weight) * l1, axis=-1)
    return masked_mean(error, view_valid & recon_valid)


def pseudo_label_loss(depth: Array, image: Array, predict: Predict, *, num_rotations: int = 4) -> Array:
    """Pseudo-labelling with rotation ensembling (Eq. 7): ``L = ‖D̂ − sg(D̄)‖₂``.

    ``D̄ = (1/K) Σ_{j=0}^{K−1} R_j⁻¹(F(R_j(I)))`` with R_j the yaw rotation by 2πj/K
    (``sphere.rotate``; j = 0 is D̂ itself, so K − 1 extra network calls). Stop-gradient on
    D̄: it is a label, and without it the loss could be lowered by degrading the ensemble
    rather than improving D̂. ‖·‖₂: masked RMSE over pixels valid in both.

    Args:
      depth: (H, W) prediction D̂ = F(I) (gradient flows).
      image: (H, W, 3) the image I.
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      num_rotations: K (static, >= 1).

    Returns:
      () scalar.
    """
    check_depth("depth", depth)
    check_image("image", image, depth.shape)
    if num_rotations < 1:
        raise ValueError(f"num_rotations must be >= 1, got {num_rotations}")
    total = depth
    if num_rotations > 1:
        yaws = 2.0 * jnp.pi * jnp.arange(1, num_rotations, dtype=jnp.float32) / num_rotations
        rotations = sphere.rotation_matrix(yaws)  # (K-1, 3, 3)
        rotated = jax.vmap(lambda r: sphere.rotate(image, r))(rotations)
        preds = predict_depths(predict, rotated, "predict")
        back = jax.vmap(lambda d, r: sphere.rotate(d, r.T))(preds, rotations)
        total = total + jnp.sum(back, axis=0)
    target = jax.lax.stop_gradient(total / num_rotations)
    return masked_rmse(depth, target, (depth > 0) & (target > 0))
