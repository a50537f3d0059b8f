"""Test-time adaptation of one method: its state and its one jit-compiled step.

``make_adapter(method, model, config) -> Adapter(init, step)``, optax's ``(init, update)``
pair in spirit: ``init(variables)`` gives the source state and ``step(state, batch, key) ->
(state, logs)`` one update, both from the same method and config, so the two can never
disagree. One step takes a batch of B target images, builds their synthetic views in-graph
when the method uses them (B × (1 + N_aug) samples in all), evaluates the method's objective
on the whole augmentation batch, and applies the optimiser update restricted to what the
method may update. Everything is traced once per (method, shapes, config): no Python
branching on traced values, so steps never retrace. The learning rate, the weight decay and
a method's ``TRACED`` hyper-parameters (ours' loss weights, bn_stats' momentum, the UDA
baselines' λ) are data held in the state, not constants of the program: steps that differ
only in them lower to one program, which JAX's compilation cache compiles once.

State is a pytree (``AdaptState``); resetting to the source model is re-using the initial
state. The protocols that drive steps over a target split are in ``protocols``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from pcal_jax import validate
from pcal_jax.config import NETWORK_DTYPES, AdaptConfig
from pcal_jax.methods import LossInputs, Method
from pcal_jax.methods.base import UPDATES

Array = jax.Array

__all__ = [
    "AdaptState",
    "Adapter",
    "apply_network",
    "make_adapter",
    "make_optimizer",
    "make_predict",
    "step_compiler_options",
    "traced_hyperparams",
    "trainable_leaves",
    "MEMORY_OPTIMIZED_SCHEDULER",
]


class AdaptState(NamedTuple):
    """Everything that changes during adaptation (a pytree; copy it to reset for free).

    params / batch_stats: the network being adapted; ref_params / ref_batch_stats: the frozen
    source network (the stretch loss's F_ref); opt_state: optax state (it holds the learning
    rate and weight decay, see ``make_optimizer``); hyperparams: the method's numeric
    hyper-parameters that enter its objective as data (``{name: () float32}``, the names its
    params class lists in ``TRACED``; e.g. ours' three loss weights); step: updates tried;
    skipped: updates skipped because the loss or a gradient was not finite.
    """

    params: Any
    batch_stats: Any
    opt_state: Any
    ref_params: Any
    ref_batch_stats: Any
    step: Array
    skipped: Array
    hyperparams: Any = None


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


def _adam_with_decay(learning_rate, weight_decay) -> optax.GradientTransformation:
    return optax.chain(optax.add_decayed_weights(weight_decay), optax.adam(learning_rate))


def make_optimizer(updates: str, params: Any, config: AdaptConfig) -> optax.GradientTransformation:
    """Adam + L2 weight decay on what ``updates`` allows; exact zeros elsewhere.

    The trainable leaves are raveled into one vector for Adam (``optax.flatten``): the same
    arithmetic per entry, and a state of a few arrays instead of a few per leaf, which XLA:CPU
    would compile a kernel each for (docs/decisions.md 33). A method that updates nothing
    through it (``updates`` "none" or "bn_stats") gets ``optax.set_to_zero()``.

    The learning rate and the decay are injected hyper-parameters (``optax.inject_hyperparams``):
    ``init`` stores ``config``'s values in the optimiser state and ``update`` reads them from
    there, so steps that differ only in them compile to one program (JAX's compilation cache
    then compiles it once: validation runs over learning rates, the loss ablation).
    """
    adam = optax.inject_hyperparams(_adam_with_decay)(learning_rate=config.learning_rate,
                                                      weight_decay=config.weight_decay)
    labels = _trainable_labels(params, updates)
    if "train" not in jax.tree_util.tree_leaves(labels):
        return optax.set_to_zero()
    return optax.multi_transform({"train": optax.flatten(adam), "freeze": optax.set_to_zero()}, labels)


def traced_hyperparams(params: Any) -> Dict[str, Array]:
    """``{name: () float32}`` of a method's params that its objective takes as data (the params
    class's ``TRACED`` names; none for classes without it, or for ``params=None``)."""
    names = getattr(type(params), "TRACED", ()) if params is not None else ()
    return {name: jnp.asarray(getattr(params, name), jnp.float32) for name in names}


def _with_hyperparams(params: Any, hyperparams: Optional[Mapping[str, Array]]) -> Any:
    """``params`` with its traced fields replaced by the state's values (tracers in a step)."""
    if not hyperparams:
        return params
    return dataclasses.replace(params, **hyperparams)


class Adapter(NamedTuple):
    """``init(variables) -> AdaptState`` and ``step(state, batch, key) -> (state, logs)``.

    ``variables`` is ``{"params", "batch_stats"}`` of the source network; ``step`` is
    jit-compiled (see ``make_adapter``).
    """

    init: Callable[[Mapping[str, Any]], AdaptState]
    step: Callable


def _all_finite(tree: Any) -> Array:
    """() bool: every entry of every leaf is finite. One reduction over the leaves raveled into a
    vector: a reduction per leaf costs XLA:CPU a kernel each (a UNet's 78 leaves: 1.8 s of a
    step's compile, for nothing)."""
    flat, _ = ravel_pytree(tree)
    return jnp.all(jnp.isfinite(flat))


def trainable_leaves(tree: Any, updates: str) -> list:
    """The leaves of ``tree`` (shaped like the network's params: the params, their gradients)
    that a method with ``Method.updates == updates`` changes, in leaf order."""
    validate.one_of("trainable_leaves: updates", updates, UPDATES)
    labels = jax.tree_util.tree_leaves(_trainable_labels(tree, updates))
    return [leaf for leaf, label in zip(jax.tree_util.tree_leaves(tree), labels) if label == "train"]


def _keep_if(ok: Array, new: Any, old: Any) -> Any:
    """``new`` where ``ok`` (a () bool), else ``old``, leaf by leaf."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def make_predict(model) -> Callable:
    """jit'd ``predict(state, images (N, H, W, 3)) -> depth (N, H, W)`` in eval mode."""

    @jax.jit
    def predict(state: AdaptState, images: Array) -> Array:
        return model.apply({"params": state.params, "batch_stats": state.batch_stats}, images, train=False)

    return predict


def _cast_floats(tree: Any, dtype) -> Any:
    return jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def apply_network(model, variables: Mapping[str, Any], images: Array, *, dtype: str = "float32", **kwargs) -> Any:
    """``model.apply(variables, images, **kwargs)`` computed in ``dtype`` (``AdaptConfig.network_dtype``).

    ``"bfloat16"``: the network runs on bfloat16 copies of ``variables`` and ``images``; its
    floating-point outputs (predictions, features) come back float32, and a gradient reaches the
    float32 ``variables`` through the casts. A collection it updates (``mutable``: BatchNorm's
    running statistics) comes back as its float32 value plus the change the bfloat16 pass made
    to it, so a running average keeps float32 precision (rounding the statistics themselves to
    bfloat16 costs up to 2⁻⁸ of their size per step, comparable to what one momentum update moves
    them). ``"float32"``: exactly ``model.apply``. Shared by the adaptation step and pretraining.
    """
    low = jnp.dtype(validate.one_of("apply_network: dtype", dtype, NETWORK_DTYPES))
    if low == jnp.float32:
        return model.apply(variables, images, **kwargs)
    low_variables = _cast_floats(variables, low)
    result = model.apply(low_variables, images.astype(low), **kwargs)
    if not kwargs.get("mutable"):
        return _cast_floats(result, jnp.float32)
    out, updated = result

    def keep_precision(old, old_low, new):
        if not jnp.issubdtype(old.dtype, jnp.floating):
            return new
        return old + (new.astype(old.dtype) - old_low.astype(old.dtype))

    merged = {name: jax.tree_util.tree_map(keep_precision, variables[name], low_variables[name], collection)
              if name in variables else _cast_floats(collection, jnp.float32)
              for name, collection in updated.items()}
    return _cast_floats(out, jnp.float32), merged


def _make_forward(model, remat: bool, dtype: str = "float32") -> Callable:
    """``forward(params, batch_stats, images, *, train, features) -> (output, batch_stats)``.

    ``dtype``: ``apply_network``'s (``AdaptConfig.network_dtype``).
    """

    def forward(params, batch_stats, images, *, train, features=False):
        def apply(params, batch_stats, images):
            variables = {"params": params, "batch_stats": batch_stats}
            if train:
                out, new_vars = apply_network(model, variables, images, dtype=dtype, train=True,
                                              return_features=features, mutable=["batch_stats"])
                return out, new_vars["batch_stats"]
            return apply_network(model, variables, images, dtype=dtype, train=False, return_features=features), batch_stats

        if remat:
            apply = jax.checkpoint(apply, policy=jax.checkpoint_policies.dots_saveable)
        return apply(params, batch_stats, images)

    return forward


def make_adapter(method: Method, model, config: AdaptConfig, *,
                 compiler_options: Optional[Mapping[str, Any]] = None) -> Adapter:
    """``method`` adapting ``model`` under ``config``, as an ``Adapter(init, step)``.

    ``step(state, batch, key)``: ``batch`` is a dict of arrays: ``images`` (B, H, W, 3) and
    ``weights`` (B,) (0 for the padding of a scene's last partial batch), plus what the
    method needs: ``depths`` (B, H, W) ground truth, ``source_images`` / ``source_depths``
    source-domain pairs. ``logs`` holds scalar ``loss``, ``skipped`` (1 if this update was
    skipped because the loss, a gradient or — for bn_stats — the new statistics were not
    finite: the state is then kept as it was) and the method's own terms.

    ``compiler_options``: XLA options for compiling this step alone (``jax.jit``'s). None: the
    project's defaults, ``step_compiler_options()`` (on CPU, XLA's YNNPACK fusions off); a
    mapping is passed as it is (``{}``: XLA's own defaults), e.g.
    ``step_compiler_options(MEMORY_OPTIMIZED_SCHEDULER)`` (same values, less temporary memory).
    JAX accepts compiler options only on a top-level jit: to trace the step inside your own
    ``jax.jit``/``lax.scan``/``make_jaxpr``, build it with ``compiler_options={}``.
    """
    if not isinstance(config, AdaptConfig):
        raise TypeError(f"config must be a pcal_jax.config.AdaptConfig, got {type(config).__name__}")
    forward = _make_forward(model, config.remat_network, config.network_dtype)
    train_mode = method.bn_mode == "train"

    def init(variables: Mapping[str, Any]) -> AdaptState:
        for name in ("params", "batch_stats"):
            if name not in variables:
                raise KeyError(f"variables need {name!r} (the network's Flax variables); got {sorted(variables)}")
        params, batch_stats = variables["params"], variables["batch_stats"]
        return AdaptState(
            params=params,
            batch_stats=batch_stats,
            opt_state=make_optimizer(method.updates, params, config).init(params),
            ref_params=params,
            ref_batch_stats=batch_stats,
            step=jnp.zeros((), jnp.int32),
            skipped=jnp.zeros((), jnp.int32),
            hyperparams=traced_hyperparams(method.params),
        )

    def step(state: AdaptState, batch: Mapping[str, Array], key: Array):
        _check_batch(batch, method)
        method_params = _with_hyperparams(method.params, state.hyperparams)
        if method.updates == "bn_stats":
            new_stats = _bn_statistics_update(forward, state, batch["images"], model.config.bn_momentum,
                                              method_params.momentum)
            ok = _all_finite(new_stats)  # one NaN pixel would poison every later prediction
            skipped = (~ok).astype(jnp.int32)
            new_state = state._replace(batch_stats=_keep_if(ok, new_stats, state.batch_stats), step=state.step + 1,
                                       skipped=state.skipped + skipped)
            return new_state, {"loss": jnp.zeros(()), "skipped": skipped}
        if method.objective is None:  # no_adaptation
            return state._replace(step=state.step + 1), {"loss": jnp.zeros(()), "skipped": jnp.zeros((), jnp.int32)}

        def predict_ref(images):
            return jax.lax.stop_gradient(forward(state.ref_params, state.ref_batch_stats, images, train=False)[0])

        def loss_fn(params):
            stats_box = {}

            def predict(images, *, features=False):
                out, new_stats = forward(params, state.batch_stats, images, train=train_mode, features=features)
                stats_box.setdefault("stats", new_stats)  # the first forward (the batch itself) sets BN stats
                return out

            inputs = LossInputs(batch=batch, key=key, predict=predict, predict_ref=predict_ref, config=config,
                                params=method_params)
            loss, logs = method.objective(inputs)
            return loss, (logs, stats_box.get("stats", state.batch_stats))

        (loss, (logs, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        optimizer = make_optimizer(method.updates, state.params, config)
        updates, new_opt_state = optimizer.update(grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)
        # Only what the method updates: the gradients of frozen leaves (tent's conv kernels) are
        # then never computed, XLA removes them.
        ok = jnp.isfinite(loss) & _all_finite(trainable_leaves(grads, method.updates))
        new_state = state._replace(
            params=_keep_if(ok, new_params, state.params),
            opt_state=_keep_if(ok, new_opt_state, state.opt_state),
            batch_stats=_keep_if(ok, new_stats, state.batch_stats),
            step=state.step + 1,
            skipped=state.skipped + (~ok).astype(jnp.int32),
        )
        logs = dict(logs)
        logs["loss"] = jnp.where(ok, loss, jnp.nan)
        logs["skipped"] = (~ok).astype(jnp.int32)
        return new_state, logs

    options = step_compiler_options() if compiler_options is None else dict(compiler_options)
    return Adapter(init=init, step=jax.jit(step, compiler_options=options or None))


# ``make_adapter(..., compiler_options=step_compiler_options(MEMORY_OPTIMIZED_SCHEDULER))``:
# XLA's memory-minimising scheduler on CPU, for this step only (the same program, ordered to keep
# fewer buffers alive).
MEMORY_OPTIMIZED_SCHEDULER = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}

# XLA:CPU (jaxlib 0.10) hands convolutions and the elementwise ops around them to YNNPACK
# fusions by default. For training programs (a forward and its backward) XLA's own kernels are
# faster from a few images up (about 2x for the paper-preset UNet; BENCHMARKS.md, the `ynn`
# blocks). LLVM at -O2 instead of XLA's -O3 compiles a step about 10 % faster at the same step
# time: the convolutions are library calls either way, only the fused elementwise kernels are
# code-generated (default preset, ours / tent / photometric: compile 0.90 / 0.90 / 0.88 x, step
# 1.01 / 1.00 / 1.03 x; `python -m experiments.bench --sections compile`, docs/decisions.md 31).
# Level 0 would miscompile chained bilinear sampling on this jaxlib (tests/conftest.py). XLA's
# fusion emitters stay on: off, the steps run 12-17 % slower (the tests turn them off, where run
# time is nothing). Evaluation (``make_predict``) keeps XLA's defaults: a small share of a sweep.
CPU_TRAINING_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_backend_optimization_level": 2}


def step_compiler_options(extra: Optional[Mapping[str, Any]] = None) -> Dict[str, Any]:
    """XLA options the project compiles its gradient steps with, plus ``extra`` (which wins).

    On CPU: ``CPU_TRAINING_COMPILER_OPTIONS``; on other backends nothing of ours.
    """
    options = dict(CPU_TRAINING_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else {}
    options.update(extra or {})
    return options



def _bn_statistics_update(forward, state: AdaptState, images: Array, flax_momentum: float, share: float):
    """Schneider et al.: move the running statistics toward the target batch statistics.

    Flax's train-mode update is ``new = m · old + (1 − m) · batch``; the batch statistics are
    recovered from it exactly and blended in with the share ``share`` (bn_stats' momentum).
    """
    _, flax_stats = forward(state.params, state.batch_stats, images, train=True)
    beta = share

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
