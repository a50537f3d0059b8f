"""Protocols: how a method meets a target split, the same budget for every method (DESIGN.md §3).

* ``online``: per scene, reset, adapt one epoch over the scene's images, then evaluate the
  adapted network on all of them;
* ``offline_5pct`` / ``offline_10pct``: per scene, reset, adapt on 5 % / 10 % of its images
  (at least one) with N_aug = 20 / 10, evaluate on the rest;
* ``continual``: like online but never reset between scenes.

``run_protocol`` drives an ``Adapter``'s step over a split and returns the predictions.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax.adapt import AdaptState
from pcal_jax.config import AdaptConfig, override

Array = jax.Array

__all__ = ["Protocol", "PROTOCOLS", "split_scene", "padded_batches", "ProtocolResult", "method_batch", "run_protocol"]


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How a method meets a target split (same budget for every method).

    reset_per_scene: restore the source state before each scene (False: continual).
    train_fraction: None adapts on all of a scene's images and evaluates on all of them
      (online); a fraction adapts on that share (at least one image) and evaluates on the rest.
    num_views: N_aug for this protocol (None keeps ``AdaptConfig.views.num_views``).
    """

    name: str
    reset_per_scene: bool = True
    train_fraction: Optional[float] = None
    num_views: Optional[int] = None

    def adapt_config(self, config: AdaptConfig) -> AdaptConfig:
        """``config`` with this protocol's N_aug."""
        return config if self.num_views is None else override(config, {"views.num_views": self.num_views})


PROTOCOLS: Dict[str, Protocol] = {
    "online": Protocol("online"),
    "offline_5pct": Protocol("offline_5pct", train_fraction=0.05, num_views=20),
    "offline_10pct": Protocol("offline_10pct", train_fraction=0.10, num_views=10),
    "continual": Protocol("continual", reset_per_scene=False),
}


def split_scene(num_images: int, fraction: Optional[float], rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """(adapt indices, eval indices) of one scene's images for a protocol's train fraction."""
    order = np.arange(num_images)
    if fraction is None:
        return order, order
    if num_images < 2:
        raise ValueError("an offline protocol needs at least 2 images per scene (one to adapt, one to evaluate)")
    order = rng.permutation(num_images)
    count = min(max(1, int(math.ceil(fraction * num_images))), num_images - 1)
    return np.sort(order[:count]), np.sort(order[count:])


def padded_batches(indices: np.ndarray, batch_size: int) -> Iterator[Tuple[np.ndarray, np.ndarray]]:
    """Fixed-size batches of ``indices``: (indices (B,), weights (B,)); the last is padded.

    Padding repeats the batch's first index with weight 0, so every step has the same shape
    (no retrace) and padded samples contribute nothing to a loss.
    """
    for start in range(0, len(indices), batch_size):
        chunk = np.asarray(indices[start : start + batch_size])
        weights = np.ones(batch_size, np.float32)
        if len(chunk) < batch_size:
            weights[len(chunk) :] = 0.0
            chunk = np.concatenate([chunk, np.full(batch_size - len(chunk), chunk[0])])
        yield chunk, weights


class ProtocolResult(NamedTuple):
    """predictions (M, H, W) for the images ``eval_indices`` (M,) of the split, in that order;
    logs: one dict of floats per step; state: the final adaptation state."""

    predictions: np.ndarray
    eval_indices: np.ndarray
    logs: List[Dict[str, float]]
    state: AdaptState


def method_batch(images: np.ndarray, weights: np.ndarray, requires: Sequence[str], *,
                 depths: Optional[np.ndarray] = None, source_images: Optional[np.ndarray] = None,
                 source_depths: Optional[np.ndarray] = None,
                 rng: Optional[np.random.Generator] = None) -> Dict[str, Array]:
    """A step's batch: ``images`` (B, H, W, 3) and ``weights`` (B,), plus only what ``requires`` names.

    ``depths`` (B, H, W) is the batch's ground truth; for the UDA baselines, B source pairs
    are drawn from the pool ``source_images`` / ``source_depths`` with ``rng``.
    """
    batch = {"images": jnp.asarray(images), "weights": jnp.asarray(weights)}
    if "depths" in requires:
        batch["depths"] = jnp.asarray(depths)
    if "source_images" in requires or "source_depths" in requires:
        pick = rng.integers(0, len(source_images), size=len(images))
        batch["source_images"] = jnp.asarray(source_images[pick])
        batch["source_depths"] = jnp.asarray(source_depths[pick])
    return batch


def run_protocol(
    step: Callable,
    predict: Callable,
    initial_state: AdaptState,
    images: np.ndarray,
    scene_ids: np.ndarray,
    protocol: Protocol,
    config: AdaptConfig,
    *,
    requires: Sequence[str] = (),
    depths: Optional[np.ndarray] = None,
    source_images: Optional[np.ndarray] = None,
    source_depths: Optional[np.ndarray] = None,
    seed: int = 0,
    progress: Optional[Callable[[int, int], None]] = None,
) -> ProtocolResult:
    """Adapt and evaluate on a split under ``protocol``.

    Args:
      step: ``make_adapter(...).step``, built with ``protocol.adapt_config(config)``.
      predict: from ``make_predict``.
      images: (N, H, W, 3) target images; scene_ids (N,): the scenes the protocol adapts per.
      requires: the method's batch needs ("depths", "source_images", "source_depths"); only
        these are given to the step, so no method sees ground truth it may not use.
      depths: (N, H, W) ground truth (only read when required).
      source_images, source_depths: the source-domain pool for UDA baselines; each step
        draws B random pairs from it.
      seed: fixes the offline split, the source pairs and every step key.
      progress: called as ``progress(done_steps, total_steps)``.
    """
    if images.ndim != 4 or scene_ids.shape != images.shape[:1]:
        raise ValueError(f"images (N, H, W, 3) and scene_ids (N,) expected, got {images.shape} and {scene_ids.shape}")
    for need, array in (("depths", depths), ("source_images", source_images), ("source_depths", source_depths)):
        if need in requires and array is None:
            raise ValueError(f"this method needs {need!r}; pass it to run_protocol")
    rng = np.random.default_rng(seed)
    base_key = jax.random.PRNGKey(seed)
    scenes = [np.flatnonzero(scene_ids == s) for s in np.unique(scene_ids)]
    plans = [split_scene(len(idx), protocol.train_fraction, rng) for idx in scenes]
    total = sum(config.epochs * math.ceil(len(a) / config.batch_size) for a, _ in plans)

    state, logs, predictions, evaluated, done = initial_state, [], [], [], 0
    for scene_index, (adapt_local, eval_local) in zip(scenes, plans):
        if protocol.reset_per_scene:
            state = initial_state
        adapt_idx, eval_idx = scene_index[adapt_local], scene_index[eval_local]
        for _ in range(config.epochs):
            for idx, weights in padded_batches(adapt_idx, config.batch_size):
                batch = method_batch(images[idx], weights, requires, depths=None if depths is None else depths[idx],
                                     source_images=source_images, source_depths=source_depths, rng=rng)
                state, step_logs = step(state, batch, jax.random.fold_in(base_key, done))
                logs.append({k: float(v) for k, v in step_logs.items()})
                done += 1
                if progress is not None:
                    progress(done, total)
        for idx, weights in padded_batches(eval_idx, config.batch_size):  # fixed shape: no retrace
            out = np.asarray(predict(state, jnp.asarray(images[idx])))
            predictions.extend(out[weights > 0])
        evaluated.extend(eval_idx.tolist())
    return ProtocolResult(np.stack(predictions), np.asarray(evaluated), logs, state)
