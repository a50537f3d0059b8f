"""What every loss shares: the ``predict`` contract, input checks, masked reductions, the oracle."""

from __future__ import annotations

from typing import Callable, Optional, Tuple

import jax
import jax.numpy as jnp

Array = jax.Array
Predict = Callable[[Array], object]


def check_depth(name: str, depth: Array, shape: Optional[Tuple[int, int]] = None) -> None:
    if depth.ndim != 2:
        raise ValueError(f"{name} must be a range map (H, W), got shape {depth.shape}")
    if shape is not None and depth.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got shape {depth.shape}")
    if not jnp.issubdtype(depth.dtype, jnp.floating):
        raise TypeError(f"{name} must be floating point, got dtype {depth.dtype}")


def check_image(name: str, image: Array, hw: Optional[Tuple[int, int]] = None) -> None:
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"{name} must be an RGB image (H, W, 3), got shape {image.shape}")
    if hw is not None and image.shape[:2] != tuple(hw):
        raise ValueError(f"{name} must be {tuple(hw)} pixels to match the depth, got shape {image.shape}")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise TypeError(f"{name} must be floating point in [0, 1], got dtype {image.dtype}")


def check_mask(name: str, mask: Array, shape) -> None:
    if mask.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got shape {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"{name} must be a boolean mask, got dtype {mask.dtype}")


def check_pose(rotation: Array, translation: Array) -> None:
    if rotation.shape != (3, 3):
        raise ValueError(f"rotation must be a (3, 3) linear map, got shape {rotation.shape}")
    if translation.shape != (3,):
        raise ValueError(f"translation must have shape (3,), got shape {translation.shape}")


def depth_of(output, shape: Tuple[int, int], what: str) -> Array:
    """The depth of a ``predict`` output (a depth map, or a (depth, features) pair)."""
    depth = output[0] if isinstance(output, (tuple, list)) else output
    if depth.shape != tuple(shape):
        raise ValueError(f"{what} returned depth of shape {depth.shape}, expected {tuple(shape)}")
    return depth


def predict_depths(predict: Predict, images: Array, what: str) -> Array:
    """``predict`` on a stack of images (N, H, W, 3) -> depths (N, H, W), one batched call."""
    return depth_of(jax.vmap(predict)(images), images.shape[:3], what)


def masked_rmse(pred: Array, target: Array, valid: Array) -> Array:
    """‖pred − target‖₂: ``sqrt(mean over valid of (pred − target)²)``; 0 if none is valid.

    NaN-free value and gradient everywhere: differences outside the mask are replaced
    *before* squaring (so an inf/NaN there cannot leak through the gradient), and the
    square root is guarded at 0 (its derivative is infinite there, e.g. pred == target).

    Args:
      pred: (...) prediction.
      target: (...) target, same shape.
      valid: (...) boolean mask, same shape.

    Returns:
      () scalar.
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred and target must have the same shape, got {pred.shape} and {target.shape}")
    check_mask("valid", valid, pred.shape)
    diff = jnp.where(valid, pred - target, 0.0)
    count = jnp.maximum(jnp.sum(valid), 1).astype(diff.dtype)
    mse = jnp.sum(diff * diff) / count
    positive = mse > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, mse, 1.0)), 0.0)


def masked_mean(values: Array, mask: Array) -> Array:
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1).astype(total.dtype)


def gt_loss(depth: Array, gt_depth: Array) -> Array:
    """Ground-truth training, the oracle (Eq. 11): ``L = ‖D̂ − D_gt‖₂`` on D_gt > 0.

    Args:
      depth: (H, W) prediction D̂ (gradient flows).
      gt_depth: (H, W) ground-truth range; 0 = no measurement.

    Returns:
      () scalar.
    """
    check_depth("depth", depth)
    check_depth("gt_depth", gt_depth, depth.shape)
    return masked_rmse(depth, gt_depth, gt_depth > 0)
