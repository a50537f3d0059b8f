"""Test-time adaptation: the adaptation state, one jit-compiled step, and the protocols.

``make_adapt_step(method, model, config)`` returns ``step(state, batch, key) -> (state, logs)``:
one call takes a batch of B target images, builds their synthetic views in-graph when the
method uses them (B × (1 + N_aug) samples in all), evaluates the method's objective on the
whole augmentation batch, and applies the optimiser update restricted to what the method may
update. Everything is traced once per (method, shapes, config): no Python branching on
traced values, so steps never retrace.

State is a pytree (``AdaptState``); resetting to the source model is re-using the initial
state. Protocols (DESIGN.md §3, issue "All twelve methods…"):

* ``online``: per scene, reset, adapt one epoch over the scene's images, then evaluate the
  adapted network on them (``eval_before_update`` scores each batch before its update instead:
  the streaming setting);
* ``offline_5pct`` / ``offline_10pct``: per scene, reset, adapt on 5 % / 10 % of its images
  (at least one) with N_aug = 20 / 10, evaluate on the rest;
* ``continual``: like online but never reset between scenes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Dict, Iterator, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pcal_jax import stretch as stretch_lib
from pcal_jax import warp

Array = jax.Array

__all__ = [
    "AdaptConfig",
    "Views",
    "make_views",
    "scene_size_flags",
    "AdaptState",
    "init_state",
    "make_adapt_step",
    "make_predict",
    "step_compiler_options",
    "MEMORY_OPTIMIZED_SCHEDULER",
    "Protocol",
    "PROTOCOLS",
    "run_protocol",
]


# --------------------------------------------------------------------------------------
# Configuration: every number of the method and the protocols is a field here.
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """Hyper-parameters shared by every method (the official code's config values).

    Optimiser: Adam with L2 weight decay added to the gradient (PyTorch ``Adam(weight_decay)``).
    ``bn_mode``: "eval" normalises with, and keeps, the source running statistics during
    adaptation (the official code); "train" normalises adaptation forwards with batch
    statistics and updates the running ones. ``None`` lets each method choose (bn_stats
    trains its statistics, everyone else uses "eval").
    """

    learning_rate: float = 1e-5
    weight_decay: float = 1e-4
    batch_size: int = 4
    epochs: int = 1
    num_views: int = 10  # N_aug synthetic views per image
    max_translation: float = 0.5  # metres, per axis, of a synthetic view's pose
    splat_max_depth: float = 20.0  # the splat weight exp(-2 d / splat_max_depth)
    # Fill the splat's holes in the view *image* (push-pull) so the network sees no black
    # speckle; the losses still use only valid pixels. The official code leaves them black.
    fill_view_holes: bool = True
    # Stretch loss / scene-size detection (Eq. 1).
    delta_low: float = 1.0
    delta_high: float = 2.5
    sigma: float = 0.8
    log_thresholds: bool = False
    log_low: float = 0.1
    log_high: float = 0.9
    # Chamfer / normal losses (Eqs. 2-3).
    num_points: int = 1024
    num_neighbors: int = 15
    max_sq_dist: float = 0.5
    knn_chunk: int = 512
    # A departure from the paper, off by default (see losses.chamfer_normal_loss): divide
    # Chamfer by the clouds' mean squared range and normal by its root, so that shrinking
    # every depth no longer lowers the losses.
    scale_invariant_geometry: bool = False
    # A departure from the paper, off by default (see losses.view_scale_ratio): divide each
    # view's prediction by its median ratio to the warped D̂ before Chamfer/normal, so the
    # network's scale bias on resampled view images does not move every depth.
    align_view_scale: bool = False
    stretch_weight: float = 1.0
    chamfer_weight: float = 1.0
    normal_weight: float = 1.0
    # BatchNorm.
    bn_mode: Optional[str] = None
    bn_stats_momentum: float = 0.1  # share of the new batch statistics per bn_stats step
    # Baseline hyper-parameters.
    mask_grid: Tuple[int, int] = (4, 8)
    mask_drop_fraction: float = 0.1
    pseudo_label_rotations: int = 4
    eval_before_update: bool = False
    # Memory, not maths: recompute the network's elementwise activations in the backward pass
    # (``jax.checkpoint`` with convolution outputs saved) instead of storing them. Same values;
    # at the paper preset −0.6 GB of XLA temporaries at no measured cost in time
    # (``python -m experiments.bench --preset paper --sections remat``).
    remat_network: bool = False

    def __post_init__(self):
        if self.batch_size < 1 or self.num_views < 0 or self.epochs < 1:
            raise ValueError("batch_size and epochs must be >= 1 and num_views >= 0")
        if self.bn_mode not in (None, "eval", "train"):
            raise ValueError(f"bn_mode must be None, 'eval' or 'train', got {self.bn_mode!r}")
        if not 0 < self.sigma < 1:
            raise ValueError(f"sigma must lie in (0, 1), got {self.sigma}")
        object.__setattr__(self, "mask_grid", tuple(int(g) for g in self.mask_grid))

    def replace(self, **changes) -> "AdaptConfig":
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------------------
# Synthetic views (the augmentation batch).
# --------------------------------------------------------------------------------------


class Views(NamedTuple):
    """N synthetic views of one panorama (batched: a leading B axis on every field).

    images (N, H, W, 3); valid (N, H, W) where the view's geometry is known; rotation (N, 3, 3)
    and translation (N, 3): the view transform ``Rᵀ (p − t)`` taking the source camera's
    points into the view (a rigid pose, or ``diag(k, k, 1)`` for a stretch); is_stretch (N,)
    bool; k (N,) the stretch factor (1 for pose views); splat_depth (N, H, W) the range the
    splat carried (0 for stretch views).
    """

    images: Array
    valid: Array
    rotation: Array
    translation: Array
    is_stretch: Array
    k: Array
    splat_depth: Array


def scene_size_flags(depth: Array, config: AdaptConfig) -> Tuple[Array, Array]:
    """(small, large) booleans () from a predicted range map (H, W): mean below δ1 / above δ2.

    With ``log_thresholds`` the mean of log depth is compared with (log_low, log_high) instead
    (the official code's variant). Valid pixels only; the decision carries no gradient.
    """
    depth = jax.lax.stop_gradient(depth)
    valid = depth > 0
    count = jnp.maximum(valid.sum(), 1)
    if config.log_thresholds:
        stat = jnp.where(valid, jnp.log(jnp.where(valid, depth, 1.0)), 0.0).sum() / count
        return stat < config.log_low, stat > config.log_high
    stat = jnp.where(valid, depth, 0.0).sum() / count
    return stat < config.delta_low, stat > config.delta_high


def _view_keys(key: Array, num_views: int) -> Array:
    return jax.random.split(key, num_views)


def _one_view(key: Array, image: Array, depth: Array, small: Array, large: Array, config: AdaptConfig):
    """One synthetic view: a random pose warp, or a random stretch for small/large scenes."""
    key_pose, key_k = jax.random.split(key)
    rotation, translation = warp.sample_relative_pose(key_pose, max_translation=config.max_translation)
    warped, splat_depth, splat_valid = warp.synthesize_view(
        image, depth, rotation, translation, max_depth=config.splat_max_depth
    )
    if config.fill_view_holes:
        warped = warp.fill_holes(warped, splat_valid)
    # Small scenes are enlarged (k ∈ [1/σ, 1/σ²]) and large ones shrunk (k ∈ [σ², σ]), the
    # ranges of Eq. 1, so the network sees the scene at a scale nearer its training data.
    exponent = jax.random.uniform(key_k, (), minval=1.0, maxval=2.0)
    k = jnp.where(small, config.sigma ** (-exponent), jnp.where(large, config.sigma**exponent, 1.0))
    use_stretch = small | large
    stretched = stretch_lib.stretch_image(image, k)
    stretch_valid = stretch_lib.stretch_depth(depth, k) > 0
    return (
        jnp.where(use_stretch, stretched, warped),
        jnp.where(use_stretch, stretch_valid, splat_valid),
        jnp.where(use_stretch, stretch_lib.stretch_transform(k), rotation),
        jnp.where(use_stretch, jnp.zeros(3), translation),
        use_stretch,
        k,
        jnp.where(use_stretch, 0.0, splat_depth),
    )


def make_views(key: Array, image: Array, depth: Array, config: AdaptConfig) -> Views:
    """``config.num_views`` synthetic views of one panorama (H, W, 3) with predicted depth (H, W).

    View i uses ``jax.random.split(key, num_views)[i]``, split again into (pose key, stretch
    key): the pose comes from ``warp.sample_relative_pose(pose_key, ...)`` and the image from
    ``warp.synthesize_view``; for a small/large scene (``scene_size_flags``) the view is
    ``stretch.stretch_image(image, k)`` with k drawn log-uniformly in the Eq. 1 range instead.
    The depth is used as given: pass it under ``stop_gradient`` when the views are targets.
    """
    small, large = scene_size_flags(depth, config)
    keys = _view_keys(key, config.num_views)
    fields = jax.vmap(lambda k: _one_view(k, image, depth, small, large, config))(keys)
    return Views(*fields)


# --------------------------------------------------------------------------------------
# State.
# --------------------------------------------------------------------------------------


class AdaptState(NamedTuple):
    """Everything that changes during adaptation (a pytree; copy it to reset for free).

    params / batch_stats: the network being adapted; ref_params / ref_batch_stats: the frozen
    source network (the stretch loss's F_ref); opt_state: optax state; step: updates tried;
    skipped: updates skipped because the loss or a gradient was not finite.
    """

    params: Any
    batch_stats: Any
    opt_state: Any
    ref_params: Any
    ref_batch_stats: Any
    step: Array
    skipped: Array


def _trainable_labels(params: Any, updates: str) -> Any:
    """'train' / 'freeze' label per parameter leaf for what a method may update."""

    def label(path, _):
        names = [getattr(p, "key", str(p)) for p in path]
        if updates == "all":
            return "train"
        if updates == "bn_affine":
            # BatchNorm scale/bias live under modules whose name contains "bn" (model.py).
            is_bn = any("bn" in str(n).lower() for n in names[:-1]) and names[-1] in ("scale", "bias")
            return "train" if is_bn else "freeze"
        return "freeze"

    return jax.tree_util.tree_map_with_path(label, params)


def make_optimizer(updates: str, params: Any, config: AdaptConfig) -> optax.GradientTransformation:
    """Adam + L2 weight decay on what ``updates`` allows; exact zeros elsewhere."""
    adam = optax.chain(optax.add_decayed_weights(config.weight_decay), optax.adam(config.learning_rate))
    return optax.multi_transform({"train": adam, "freeze": optax.set_to_zero()}, _trainable_labels(params, updates))


def init_state(method, variables: Mapping[str, Any], config: AdaptConfig) -> AdaptState:
    """The initial (source) adaptation state of ``method`` from ``{"params", "batch_stats"}``."""
    params, batch_stats = variables["params"], variables["batch_stats"]
    optimizer = make_optimizer(method.updates, params, config)
    return AdaptState(
        params=params,
        batch_stats=batch_stats,
        opt_state=optimizer.init(params),
        ref_params=params,
        ref_batch_stats=batch_stats,
        step=jnp.zeros((), jnp.int32),
        skipped=jnp.zeros((), jnp.int32),
    )


# --------------------------------------------------------------------------------------
# The step.
# --------------------------------------------------------------------------------------


def _all_finite(tree: Any) -> Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(True)


def _bn_mode(method, config: AdaptConfig) -> str:
    return config.bn_mode if config.bn_mode is not None else method.bn_mode


def make_predict(model) -> Callable:
    """jit'd ``predict(state, images (N, H, W, 3)) -> depth (N, H, W)`` in eval mode."""

    @jax.jit
    def predict(state: AdaptState, images: Array) -> Array:
        return model.apply({"params": state.params, "batch_stats": state.batch_stats}, images, train=False)

    return predict


def make_adapt_step(method, model, config: AdaptConfig, *, compiler_options: Optional[Mapping[str, Any]] = None
                    ) -> Callable:
    """Compile ``method`` into ``step(state, batch, key) -> (state, logs)``.

    ``batch`` is a dict of arrays: ``images`` (B, H, W, 3) and ``weights`` (B,) (0 for the
    padding of a scene's last partial batch), plus what the method needs: ``depths`` (B, H, W)
    ground truth, ``source_images`` / ``source_depths`` source-domain pairs. ``logs`` holds
    scalar ``loss``, ``skipped`` (1 if this update was skipped as non-finite) and the
    method's own terms.

    ``compiler_options``: XLA options for compiling this step alone (``jax.jit``'s). None: the
    project's defaults, ``step_compiler_options()`` (on CPU, XLA's YNNPACK fusions off); a
    mapping is passed as it is (``{}``: XLA's own defaults), e.g.
    ``step_compiler_options(MEMORY_OPTIMIZED_SCHEDULER)`` (same values; at the paper preset
    ≈ 1.1 GB less temporary memory, ``python -m experiments.bench --preset paper --sections step``).
    JAX accepts compiler options only on a top-level jit: to trace the step inside your own
    ``jax.jit``/``lax.scan``/``make_jaxpr``, build it with ``compiler_options={}`` (the same
    computation; its speed then follows the outer jit's options).
    """
    from pcal_jax.methods import LossInputs  # methods imports adapt's config; avoid a cycle

    bn_mode = _bn_mode(method, config)

    def forward(params, batch_stats, images, *, train, features=False):
        def apply(params, batch_stats, images):
            variables = {"params": params, "batch_stats": batch_stats}
            if train:
                out, new_vars = model.apply(variables, images, train=True, return_features=features,
                                            mutable=["batch_stats"])
                return out, new_vars["batch_stats"]
            return model.apply(variables, images, train=False, return_features=features), batch_stats

        if config.remat_network:
            apply = jax.checkpoint(apply, policy=jax.checkpoint_policies.dots_saveable)
        return apply(params, batch_stats, images)

    def step(state: AdaptState, batch: Mapping[str, Array], key: Array):
        _check_batch(batch, method)
        optimizer = make_optimizer(method.updates, state.params, config)
        ref_predict = lambda images: jax.lax.stop_gradient(  # noqa: E731 - a tiny closure
            forward(state.ref_params, state.ref_batch_stats, images, train=False)[0]
        )

        if method.updates == "bn_stats":
            new_stats = _bn_statistics_update(forward, state, batch["images"], model.config.bn_momentum, config)
            new_state = state._replace(batch_stats=new_stats, step=state.step + 1)
            return new_state, {"loss": jnp.zeros(()), "skipped": jnp.zeros((), jnp.int32)}

        if method.objective is None:  # no_adaptation
            return state._replace(step=state.step + 1), {"loss": jnp.zeros(()), "skipped": jnp.zeros((), jnp.int32)}

        def loss_fn(params):
            stats_box = {}

            def predict(images, *, features=False):
                out, new_stats = forward(params, state.batch_stats, images, train=bn_mode == "train", features=features)
                stats_box.setdefault("stats", new_stats)  # the first forward (the batch itself) sets BN stats
                return out

            inputs = LossInputs(
                batch=batch, key=key, predict=predict, predict_ref=ref_predict, config=config
            )
            loss, logs = method.objective(inputs)
            return loss, (logs, stats_box.get("stats", state.batch_stats))

        (loss, (logs, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, new_opt_state = optimizer.update(grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)
        ok = jnp.isfinite(loss) & _all_finite(grads)
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)  # noqa: E731
        new_state = state._replace(
            params=keep(new_params, state.params),
            opt_state=keep(new_opt_state, state.opt_state),
            batch_stats=keep(new_stats, state.batch_stats),
            step=state.step + 1,
            skipped=state.skipped + (~ok).astype(jnp.int32),
        )
        logs = dict(logs)
        logs["loss"] = jnp.where(ok, loss, jnp.nan)
        logs["skipped"] = (~ok).astype(jnp.int32)
        return new_state, logs

    options = step_compiler_options() if compiler_options is None else dict(compiler_options)
    return jax.jit(step, compiler_options=options or None)


# ``make_adapt_step(..., compiler_options=step_compiler_options(MEMORY_OPTIMIZED_SCHEDULER))``:
# XLA's memory-minimising scheduler on CPU, for this step only (the same program, ordered to keep
# fewer buffers alive).
MEMORY_OPTIMIZED_SCHEDULER = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}

# XLA:CPU (jaxlib 0.10) hands convolutions and the elementwise ops around them to YNNPACK
# fusions by default. For training programs (a forward and its backward) XLA's own kernels are
# faster from a few images up: the paper-preset UNet's fwd+bwd at batch 4 14.9 s with the fusions,
# 6.7 s without; the default preset's at batch 10 191 → 177 ms, at batch 1 the same (BENCHMARKS.md,
# the `ynn` blocks: ``python -m experiments.bench [--preset paper] --sections ynn``). Evaluation
# (``make_predict``) keeps XLA's defaults: its cost is a small share of a sweep.
CPU_TRAINING_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def step_compiler_options(extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """XLA options the project compiles its gradient steps with, plus ``extra`` (which wins).

    On CPU: ``CPU_TRAINING_COMPILER_OPTIONS``; on other backends nothing of ours.
    """
    options = dict(CPU_TRAINING_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else {}
    options.update(extra or {})
    return options


def _bn_statistics_update(forward, state: AdaptState, images: Array, flax_momentum: float, config: AdaptConfig):
    """Schneider et al.: move the running statistics toward the target batch statistics.

    Flax's train-mode update is ``new = m · old + (1 − m) · batch``; the batch statistics are
    recovered from it exactly and blended with the configured share ``bn_stats_momentum``.
    """
    _, flax_stats = forward(state.params, state.batch_stats, images, train=True)
    beta = config.bn_stats_momentum

    def blend(new, old):
        batch_stat = (new - flax_momentum * old) / (1.0 - flax_momentum)
        return (1.0 - beta) * old + beta * batch_stat

    return jax.tree_util.tree_map(blend, flax_stats, state.batch_stats)


def _check_batch(batch: Mapping[str, Array], method) -> None:
    # Shapes are static: this runs once per trace and names the missing piece clearly.
    for name in ("images", "weights") + tuple(method.requires):
        if name not in batch:
            raise KeyError(f"method {method.name!r} needs batch[{name!r}]; batch has {sorted(batch)}")
    images = batch["images"]
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"batch['images'] must be (B, H, W, 3), got {images.shape}")
    if batch["weights"].shape != images.shape[:1]:
        raise ValueError(f"batch['weights'] must be (B,) = {images.shape[:1]}, got {batch['weights'].shape}")


# --------------------------------------------------------------------------------------
# Protocols.
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How a method meets a target split (same budget for every method).

    reset_per_scene: restore the source state before each scene (False: continual).
    train_fraction: None adapts on all of a scene's images and evaluates on all of them
      (online); a fraction adapts on that share (at least one image) and evaluates on the rest.
    num_views: N_aug for this protocol (None keeps ``AdaptConfig.num_views``).
    """

    name: str
    reset_per_scene: bool = True
    train_fraction: Optional[float] = None
    num_views: Optional[int] = None

    def adapt_config(self, config: AdaptConfig) -> AdaptConfig:
        """``config`` with this protocol's N_aug."""
        return config if self.num_views is None else config.replace(num_views=self.num_views)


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
      step: from ``make_adapt_step`` (built with ``protocol.adapt_config(config)``).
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
        streamed = {}
        for _ in range(config.epochs):
            for idx, weights in padded_batches(adapt_idx, config.batch_size):
                if config.eval_before_update and protocol.train_fraction is None:
                    before = np.asarray(predict(state, jnp.asarray(images[idx])))
                    for j, (i, w) in enumerate(zip(idx, weights)):
                        if w > 0 and i not in streamed:
                            streamed[int(i)] = before[j]
                batch = method_batch(images[idx], weights, requires, depths=None if depths is None else depths[idx],
                                     source_images=source_images, source_depths=source_depths, rng=rng)
                state, step_logs = step(state, batch, jax.random.fold_in(base_key, done))
                logs.append({k: float(v) for k, v in step_logs.items()})
                done += 1
                if progress is not None:
                    progress(done, total)
        if streamed:
            predictions.extend(streamed[int(i)] for i in eval_idx)
        else:
            for idx, weights in padded_batches(eval_idx, config.batch_size):  # fixed shape: no retrace
                out = np.asarray(predict(state, jnp.asarray(images[idx])))
                predictions.extend(out[weights > 0])
        evaluated.extend(eval_idx.tolist())
    return ProtocolResult(np.stack(predictions), np.asarray(evaluated), logs, state)
