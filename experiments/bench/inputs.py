"""Inputs shared by the measurements: rendered panoramas, network weights, network functions."""

from __future__ import annotations

from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import checkpoint as ckpt_lib
from pcal_jax.adapt import apply_network, trainable_leaves
from pcal_jax.data import DATA_PRESETS, load_split, make_scene, render_panorama, sample_camera_positions, split_cache_path
from pcal_jax.model import MODEL_PRESETS, init_variables, make_model

# Predicted-depth bias of the random-init network (metres): the network then predicts ≈ this
# everywhere, which selects the stretch branch of ours (mean depth < δ1 = 1 m: a "small"
# scene) or not (between δ1 and δ2). The network's cost does not depend on the weights, but the
# losses' kNN does (its search ends sooner on smooth surfaces): steps are timed on the shipped
# source checkpoint where there is one (``step_network``).
BRANCH_BIAS = {"none": 1.75, "stretch": 0.5}
# The source checkpoint's depths are scaled by this for the stretch branch: its head is a ReLU
# of a 1×1 conv, so scaling that conv's kernel and bias scales every depth exactly — the same
# surfaces, at the scale of a small room.
STRETCH_DEPTH_SCALE = 0.5
# The target room the steps are timed on: the shipped network (8038f10ec5ee) predicts it at a
# mean range of 1.8 m, mid-way in the medium band, so the plain checkpoint leaves the stretch
# branch out and the scaled one (0.9 m) takes it (tests/test_bench.py checks both after a retrain).
STEP_ROOM_SEED = 102


def rendered_batch(num: int, height: int, width: int, *, style: str = "target", size: str = "medium",
                   seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """``num`` ray-cast panoramas of procedural scenes: images (num, H, W, 3), depths (num, H, W)."""
    images, depths = [], []
    for i in range(num):
        scene = make_scene(seed + i, size=size, style=style)
        position = sample_camera_positions(scene, 1, seed=seed + i)[0]
        rgb, depth = render_panorama(scene, position, height=height, width=width)
        images.append(np.asarray(rgb, np.float32))
        depths.append(np.asarray(depth, np.float32))
    return np.stack(images), np.stack(depths)


def _with_prediction_conv(variables: Mapping[str, Any], change: Callable[[str, Any], Any]) -> dict:
    """``variables`` with each parameter of the depth head's 1×1 conv (``pred/conv``: kernel,
    bias) replaced by ``change(name, value)``; everything else shared, nothing mutated."""
    params = dict(variables["params"])
    pred = dict(params["pred"])
    pred["conv"] = {name: change(name, value) for name, value in pred["conv"].items()}
    params["pred"] = pred
    return {"params": params, "batch_stats": variables["batch_stats"]}


def network_variables(model, *, depth_bias: Optional[float] = None) -> dict:
    """Random-init variables (key 0) of ``model``, with the prediction bias set if given."""
    variables = init_variables(model, jax.random.PRNGKey(0))
    if depth_bias is None:
        return variables
    return _with_prediction_conv(
        variables, lambda name, value: jnp.full_like(value, depth_bias) if name == "bias" else value)


def step_batch(method, b: int, height: int, width: int) -> Dict[str, Any]:
    """A batch for ``method``'s step: rendered target images (+ what the method requires)."""
    images, depths = rendered_batch(b, height, width, style="target", seed=STEP_ROOM_SEED)
    batch = {"images": jnp.asarray(images), "weights": jnp.ones((b,), jnp.float32)}
    if "depths" in method.requires:
        batch["depths"] = jnp.asarray(depths)
    if "source_images" in method.requires:
        src_images, src_depths = rendered_batch(b, height, width, style="source", seed=200)
        batch["source_images"], batch["source_depths"] = jnp.asarray(src_images), jnp.asarray(src_depths)
    return batch


def step_network(model, model_preset: str, branch: str) -> Tuple[dict, str]:
    """(variables, description) a step is timed with in ``branch`` ("none" or "stretch").

    The shipped source checkpoint of ``model_preset`` when there is one — what a sweep adapts,
    so the kNN searches the surfaces it really meets — with its depths scaled by
    ``STRETCH_DEPTH_SCALE`` for the stretch branch; else random init with ``BRANCH_BIAS``.
    """
    path = ckpt_lib.assets_dir() / f"source_{model_preset}.msgpack"
    if not path.exists():
        return network_variables(model, depth_bias=BRANCH_BIAS[branch]), "random init (no checkpoint)"
    ckpt = ckpt_lib.load_checkpoint(path, config=MODEL_PRESETS[model_preset])
    variables = ckpt.variables
    text = f"source checkpoint {path.name} (sha256 {ckpt.metadata.get('content_sha256', '?')[:12]})"
    if branch == "stretch":
        variables = _with_prediction_conv(variables, lambda _, value: value * STRETCH_DEPTH_SCALE)
        text += f", depths × {STRETCH_DEPTH_SCALE} for the stretch branch"
    return variables, text


def source_network(model_preset: str) -> Tuple[dict, str]:
    """(variables, description): the shipped source checkpoint if present, else random init."""
    return step_network(make_model(model_preset), model_preset, "none")


def target_images(model_preset: str, num: int) -> Tuple[np.ndarray, np.ndarray, str]:
    """Target-split images at the model preset's resolution: the cached split if it matches, else rendered."""
    height, width = MODEL_PRESETS[model_preset].resolution
    for name, data in DATA_PRESETS.items():
        if (data.height, data.width) == (height, width) and split_cache_path(data, "target").exists():
            split, _ = load_split(data, "target", progress=False)
            return split.images[:num], split.depths[:num], f"target split of data preset {name!r}"
    images, depths = rendered_batch(num, height, width, seed=400)
    return images, depths, "rendered target-style scenes"


def network_functions(model, variables, *, dtype: str = "float32"):
    """jit'd network evaluations keyed by kind: fwd / ref / fwd_train / fwdbwd / fwdbwd_bn (params, images) -> out.

    ``fwdbwd`` is the gradient of the summed prediction w.r.t. the parameters (eval-mode
    BatchNorm, as every method but bn_stats adapts), ``fwdbwd_bn`` w.r.t. BatchNorm's affine
    parameters only (what tent updates: a backward through every layer, no kernel gradient);
    with ``dtype="bfloat16"`` parameters and images are cast inside, as
    ``AdaptConfig.network_dtype`` does (the gradient comes back in float32).
    """
    stats = variables["batch_stats"]

    def forward(params, images):  # the step's own network apply (adapt.apply_network), in ``dtype``
        return apply_network(model, {"params": params, "batch_stats": stats}, images, dtype=dtype, train=False)

    def forward_train(params, images):
        out, new = model.apply({"params": params, "batch_stats": stats}, images, train=True, mutable=["batch_stats"])
        return out, new

    grad = jax.grad(lambda p, x: jnp.sum(forward(p, x)))

    def grad_bn_affine(params, images):  # only BatchNorm's scale and bias: XLA drops the kernel gradients
        return trainable_leaves(grad(params, images), "bn_affine")

    fwd = jax.jit(forward)
    return {"fwd": fwd, "ref": fwd, "fwd_train": jax.jit(forward_train), "fwdbwd": jax.jit(grad),
            "fwdbwd_bn": jax.jit(grad_bn_affine)}
