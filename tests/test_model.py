"""Tests of the Pano3D-layout UNet: layout, names, shapes, BatchNorm modes, jit behaviour."""

from __future__ import annotations

import chex
import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax import model as M
from pcal_jax.model import MODEL_PRESETS, ModelConfig, UNet, count_params, init_variables, make_model

SMOKE = MODEL_PRESETS["smoke"]


@pytest.fixture(scope="module")
def smoke():
    """The smoke model, its variables and one jitted apply per mode, shared by the tests."""
    model = make_model("smoke")
    variables = init_variables(model, jax.random.key(0))
    images = jax.random.uniform(jax.random.key(1), (3, 16, 32, 3), jnp.float32)

    @jax.jit
    def predict(variables, images):
        return model.apply(variables, images, train=False, return_features=True)

    @jax.jit
    def train_apply(variables, images):
        return model.apply(variables, images, train=True, mutable=["batch_stats"])

    return dict(model=model, variables=variables, images=images, predict=predict, train_apply=train_apply)


# ---------------------------------------------------------------- layout and names

def _pano3d_state_dict_shapes(features, bottleneck, blocks=2, bottleneck_blocks=2):
    """PyTorch state-dict keys -> shapes of Pano3D's UNet, written from its construction rules."""
    shapes = {}

    def conv_block(prefix, cin, cout):
        shapes[f"{prefix}.conv.weight"] = (cout, cin, 3, 3)
        shapes[f"{prefix}.conv.bias"] = (cout,)
        for leaf in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.activation.bn.{leaf}"] = (cout,)

    cin = 3
    for f in features:
        for i in range(blocks):
            conv_block(f"enc.enc_block{f}.enc{f}_{i}", cin if i == 0 else f, f)
        cin = f
    for i in range(bottleneck_blocks):
        conv_block(f"bottleneck.bottleneck{i}", features[-1] if i == 0 else bottleneck, bottleneck)
    for f in reversed(features):
        shapes[f"up.up{f}.1.weight"] = (f, 2 * f, 1, 1)
        for i in range(blocks):
            conv_block(f"dec.dec_block{f}.dec{f}_{i}", 2 * f if i == 0 else f, f)
    shapes["pred.conv.weight"] = (1, features[0], 1, 1)
    shapes["pred.conv.bias"] = (1,)
    return shapes


def _torch_key_to_flax(key, shape):
    """The leaf renaming an importer applies (and only that): path and Flax shape."""
    parts = key.split(".")
    leaf, path = parts[-1], parts[:-1]
    if leaf == "weight" and len(shape) == 4:
        return ("params", *path, "kernel"), (shape[2], shape[3], shape[1], shape[0])  # OIHW -> HWIO
    renamed = {"weight": ("params", "scale"), "bias": ("params", "bias"),
               "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}
    collection, name = renamed[leaf]
    return (collection, *path, name), shape


@pytest.mark.parametrize("preset", sorted(MODEL_PRESETS))
def test_variables_map_one_to_one_onto_pano3d_state_dict(preset):
    cfg = MODEL_PRESETS[preset]
    model = make_model(cfg)
    dummy = jax.ShapeDtypeStruct((1, cfg.size_multiple, cfg.size_multiple, 3), jnp.float32)
    variables = jax.eval_shape(lambda x: model.init(jax.random.key(0), x, train=False), dummy)
    ours = {tuple(k): v.shape for k, v in flax.traverse_util.flatten_dict(flax.core.unfreeze(variables)).items()}
    expected = dict(_torch_key_to_flax(k, s) for k, s in _pano3d_state_dict_shapes(cfg.features, cfg.bottleneck).items())
    assert ours == expected


def test_paper_preset_is_pano3d_and_parameter_count_is_hand_formula():
    cfg = MODEL_PRESETS["paper"]
    assert cfg.features == (32, 64, 128, 256, 512) and cfg.bottleneck == 1024
    # Hand count: conv3x3 = 9·cin·cout + cout, BN = 2·c, up 1x1 = 2f·f, pred = f0 + 1.
    def block(cin, cout):
        return 9 * cin * cout + cout + 2 * cout
    total, cin = 0, 3
    for f in cfg.features:
        total += block(cin, f) + block(f, f)
        cin = f
    total += block(cfg.features[-1], 1024) + block(1024, 1024)
    for f in cfg.features:
        total += 2 * f * f + block(2 * f, f) + block(f, f)
    total += cfg.features[0] + 1
    model = make_model(cfg)
    params = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 32, 32, 3)), train=False))["params"]
    assert count_params(params) == total == 29_010_433


# ---------------------------------------------------------------- building blocks vs NumPy

def _np_antialiased_max_pool(x):
    """PyTorch AntialiasedMaxPool2d(kernel 3) by brute force on (H, W) NumPy arrays."""
    h, w = x.shape
    padded = np.full((h + 2, w + 2), -np.inf)
    padded[1:-1, 1:-1] = x
    pooled = np.array([[padded[i:i + 3, j:j + 3].max() for j in range(w)] for i in range(h)])
    return _np_blur_down(pooled)


@pytest.mark.parametrize("shape", [(8, 16), (6, 10), (5, 7)])
def test_antialiased_max_pool_matches_brute_force(shape):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, *shape, 3)).astype(np.float32)
    out = np.asarray(jax.jit(M.antialiased_max_pool)(x))
    expected = np.stack([np.stack([_np_antialiased_max_pool(x[b, :, :, c]) for c in range(3)], -1) for b in range(2)])
    assert out.shape == expected.shape
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


def _np_linear_transpose(f, shape, g):
    """Jᵀg of a linear map f on NumPy arrays of ``shape``, by brute force: f of every basis array."""
    basis = np.eye(int(np.prod(shape))).reshape(-1, *shape)
    matrix = np.stack([f(e).ravel() for e in basis], axis=1)  # (outputs, inputs)
    return (matrix.T @ g.ravel()).reshape(shape)


def _np_blur_down(x):
    """The pool's second half on (H, W): reflect-pad by one, [1,2,1]⊗[1,2,1]/16 at stride 2."""
    refl = np.pad(x, 1, mode="reflect")
    filt = np.outer([1, 2, 1], [1, 2, 1]) / 16.0
    oh, ow = (x.shape[0] - 1) // 2 + 1, (x.shape[1] - 1) // 2 + 1
    return np.array([[np.sum(refl[2 * i:2 * i + 3, 2 * j:2 * j + 3] * filt) for j in range(ow)] for i in range(oh)])


@pytest.mark.parametrize("shape", [(8, 16), (4, 6), (2, 4), (5, 7)])
def test_antialiased_max_pool_gradient_matches_brute_force(shape):
    # Even sizes take the written-out transpose of the blur, odd ones autodiff: both must be
    # Jᵀg of the brute-force blur, chained with the max pool's first-maximum rule.
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2, *shape, 3)).astype(np.float32)  # continuous: no ties
    out_shape = ((shape[0] - 1) // 2 + 1, (shape[1] - 1) // 2 + 1)
    g = rng.normal(size=(2, *out_shape, 3)).astype(np.float32)
    _, vjp = jax.vjp(M.antialiased_max_pool, jnp.asarray(x))
    (grad,) = jax.jit(vjp)(jnp.asarray(g))
    for b in range(2):
        for c in range(3):
            through_blur = _np_linear_transpose(_np_blur_down, shape, g[b, :, :, c])
            np.testing.assert_allclose(np.asarray(grad)[b, :, :, c], _np_max_pool_3x3_grad(x[b, :, :, c], through_blur),
                                       rtol=1e-5, atol=1e-6)


def _np_max_pool_3x3_grad(x, g):
    """Gradient of sum(g * maxpool3x3(x)) by brute force: each window's first maximum
    (row-major, PyTorch's and XLA's select rule) receives that output's g."""
    h, w = x.shape
    padded = np.full((h + 2, w + 2), -np.inf)
    padded[1:-1, 1:-1] = x
    grad = np.zeros((h + 2, w + 2))
    for i in range(h):
        for j in range(w):
            window = padded[i:i + 3, j:j + 3]
            di, dj = np.unravel_index(np.argmax(window), (3, 3))  # argmax: first maximum, row-major
            grad[i + di, j + dj] += g[i, j]
    return grad[1:-1, 1:-1]


@pytest.mark.parametrize("shape", [(8, 16), (5, 7)])
def test_max_pool_3x3_value_and_gradient_match_brute_force_with_ties(shape):
    # ReLU-then-rounded values: many equal maxima in a window, where the choice of the
    # winner decides the gradient.
    rng = np.random.default_rng(1)
    x = np.maximum(rng.normal(size=(2, *shape, 3)), 0).round(1).astype(np.float32)
    g = rng.normal(size=x.shape).astype(np.float32)
    value, vjp = jax.vjp(jax.jit(M.max_pool_3x3), jnp.asarray(x))
    (grad,) = jax.jit(vjp)(jnp.asarray(g))
    for b in range(2):
        for c in range(3):
            padded = np.pad(x[b, :, :, c], 1, constant_values=-np.inf)
            expected = [[padded[i:i + 3, j:j + 3].max() for j in range(shape[1])] for i in range(shape[0])]
            np.testing.assert_array_equal(np.asarray(value)[b, :, :, c], expected)
            np.testing.assert_allclose(np.asarray(grad)[b, :, :, c], _np_max_pool_3x3_grad(x[b, :, :, c], g[b, :, :, c]),
                                       rtol=1e-6, atol=1e-6)
    assert float(np.mean(x == 0)) > 0.3  # the ties really occur


def _np_upsample_bilinear_2x(x):
    """PyTorch bilinear interpolate, align_corners=False, scale 2, on (H, W)."""
    h, w = x.shape

    def taps(n_out, n_in):
        src = np.maximum((np.arange(n_out) + 0.5) / 2.0 - 0.5, 0.0)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, src - i0

    y0, y1, fy = taps(2 * h, h)
    x0, x1, fx = taps(2 * w, w)
    top = x[y0][:, x0] * (1 - fx) + x[y0][:, x1] * fx
    bottom = x[y1][:, x0] * (1 - fx) + x[y1][:, x1] * fx
    return top * (1 - fy)[:, None] + bottom * fy[:, None]


def test_upsample_matches_pytorch_bilinear_formula():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 3, 5, 4)).astype(np.float32)
    out = np.asarray(jax.jit(M.upsample_bilinear_2x)(x))
    expected = np.stack([np.stack([_np_upsample_bilinear_2x(x[b, :, :, c]) for c in range(4)], -1) for b in range(2)])
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shape", [(3, 5), (1, 4)])
def test_upsample_gradient_is_the_transpose_of_the_bilinear_formula(shape):
    rng = np.random.default_rng(4)
    x = rng.normal(size=(2, *shape, 2)).astype(np.float32)
    g = rng.normal(size=(2, 2 * shape[0], 2 * shape[1], 2)).astype(np.float32)
    _, vjp = jax.vjp(M.upsample_bilinear_2x, jnp.asarray(x))
    (grad,) = jax.jit(vjp)(jnp.asarray(g))
    for b in range(2):
        for c in range(2):
            expected = _np_linear_transpose(_np_upsample_bilinear_2x, shape, g[b, :, :, c])
            np.testing.assert_allclose(np.asarray(grad)[b, :, :, c], expected, rtol=1e-5, atol=1e-6)


def test_relu_bn_train_and_eval_against_hand_computation():
    x = jnp.asarray(np.random.default_rng(2).normal(size=(4, 3, 5, 2)), jnp.float32)
    layer = M.ReluBN(momentum=0.9, epsilon=1e-5)
    stats = {"mean": jnp.array([0.3, -0.2]), "var": jnp.array([2.0, 0.5])}
    params = {"scale": jnp.array([1.5, 0.7]), "bias": jnp.array([0.1, -0.4])}
    initial = layer.init(jax.random.key(0), x, train=False)
    assert jax.tree_util.tree_map(jnp.shape, initial) == {"params": {"bn": {"bias": (2,), "scale": (2,)}},
                                                         "batch_stats": {"bn": {"mean": (2,), "var": (2,)}}}
    variables = {"params": {"bn": params}, "batch_stats": {"bn": stats}}
    r = np.maximum(np.asarray(x), 0.0)
    # eval: the running statistics
    out = layer.apply(variables, x, train=False)
    expected = (r - np.asarray(stats["mean"])) / np.sqrt(np.asarray(stats["var"]) + 1e-5) * params["scale"] + params["bias"]
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)
    # train: the batch statistics (biased variance), running averages updated with momentum 0.9
    out, updates = layer.apply(variables, x, train=True, mutable=["batch_stats"])
    mean, var = r.mean(axis=(0, 1, 2)), r.var(axis=(0, 1, 2))
    expected = (r - mean) / np.sqrt(var + 1e-5) * params["scale"] + params["bias"]
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(updates["batch_stats"]["bn"]["mean"], 0.9 * stats["mean"] + 0.1 * mean, rtol=1e-5)
    np.testing.assert_allclose(updates["batch_stats"]["bn"]["var"], 0.9 * stats["var"] + 0.1 * var, rtol=1e-5)


# ---------------------------------------------------------------- the whole network

@pytest.mark.parametrize("preset,size", [("smoke", (16, 32)), ("default", (16, 32)), ("paper", (32, 64))])
def test_shapes_and_dtypes_for_every_preset(preset, size):
    model = make_model(preset)
    images = jax.ShapeDtypeStruct((2, *size, 3), jnp.float32)
    variables = jax.eval_shape(lambda x: model.init(jax.random.key(0), x, train=False), images)
    depth, feats = jax.eval_shape(lambda v, x: model.apply(v, x, train=False, return_features=True), variables, images)
    assert depth.shape == (2, *size) and depth.dtype == jnp.float32
    assert feats.shape == (2, *size, MODEL_PRESETS[preset].features[0]) and feats.dtype == jnp.float32
    (depth_t, feats_t), updates = jax.eval_shape(
        lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"], return_features=True), variables, images)
    assert depth_t.shape == depth.shape and feats_t.shape == feats.shape
    assert jax.tree_util.tree_structure(updates["batch_stats"]) == jax.tree_util.tree_structure(variables["batch_stats"])


def test_default_preset_keeps_bottleneck_at_least_4x8():
    cfg = MODEL_PRESETS["default"]
    assert cfg.resolution == (64, 128)
    bh, bw = cfg.bottleneck_shape(*cfg.resolution)
    assert bh >= 4 and bw >= 8  # DESIGN.md §8: XLA's CPU conv crawls at 2x4
    assert count_params(jax.eval_shape(lambda: init_variables(make_model(cfg), jax.random.key(0)))) * 4 < 10e6


def test_init_is_deterministic_in_the_key(smoke):
    again = init_variables(smoke["model"], jax.random.key(0))
    other = init_variables(smoke["model"], jax.random.key(1))
    same = jax.tree_util.tree_map(lambda a, b: bool(jnp.all(a == b)), smoke["variables"], again)
    assert all(jax.tree_util.tree_leaves(same))
    kernel = ("params", "enc", "enc_block4", "enc4_0", "conv", "kernel")
    a, b = (flax.traverse_util.flatten_dict(v)[kernel] for v in (smoke["variables"], other))
    assert float(jnp.max(jnp.abs(a - b))) > 0


def test_smoke_forward_real_values(smoke):
    depth, feats = smoke["predict"](smoke["variables"], smoke["images"])
    assert depth.shape == (3, 16, 32) and feats.shape == (3, 16, 32, SMOKE.features[0])
    assert depth.dtype == jnp.float32 and feats.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(depth)))
    # at initialisation the prediction sits around the bias init (1 m), and is >= 0
    assert bool(jnp.all(depth >= 0)) and 0.0 < float(depth.mean()) < 5.0


def test_output_is_relu_of_a_1x1_conv_of_the_features_hence_nonnegative(smoke):
    v = smoke["variables"]
    _, feats = smoke["predict"](v, smoke["images"])
    kernel = np.asarray(v["params"]["pred"]["conv"]["kernel"])[0, 0, :, 0]
    pre = np.asarray(feats) @ kernel  # pre-activation without the bias
    params = flax.core.unfreeze(v["params"])
    params["pred"]["conv"]["bias"] = jnp.array([-float(np.median(pre))])  # half the pixels go below 0
    depth, _ = smoke["predict"]({"params": params, "batch_stats": v["batch_stats"]}, smoke["images"])
    np.testing.assert_allclose(depth, np.maximum(pre - np.median(pre), 0.0), rtol=1e-4, atol=1e-5)
    assert bool(jnp.all(depth >= 0))
    assert 0.3 < float(jnp.mean(depth == 0)) < 0.7  # the ReLU clipped about half


def test_eval_mode_is_per_image_train_mode_uses_batch_statistics(smoke):
    v, images = smoke["variables"], smoke["images"]
    # Non-trivial running statistics, so that eval differs from a fresh BN.
    _, updates = smoke["train_apply"](v, images)
    v = {"params": v["params"], "batch_stats": updates["batch_stats"]}
    # The same first image with other batch-mates (same batch size: one compile serves all).
    others = jnp.concatenate([images[:1], jax.random.uniform(jax.random.key(7), (2, 16, 32, 3)) ** 2])
    batched, _ = smoke["predict"](v, images)
    with_others, _ = smoke["predict"](v, others)
    np.testing.assert_allclose(batched[0], with_others[0], rtol=1e-5, atol=1e-5)  # eval: batch-mates do not matter

    train_a, _ = smoke["train_apply"](v, images)
    train_b, _ = smoke["train_apply"](v, others)
    assert float(jnp.max(jnp.abs(train_a[0] - train_b[0]))) > 1e-4  # train: they do
    assert float(jnp.max(jnp.abs(train_a[0] - batched[0]))) > 1e-4  # and train != eval


def test_train_mode_updates_running_stats_and_eval_mode_does_not(smoke):
    v, images = smoke["variables"], smoke["images"]
    _, updates = smoke["train_apply"](v, images)
    new_stats = updates["batch_stats"]
    changed = jax.tree_util.tree_map(lambda a, b: bool(jnp.any(a != b)), v["batch_stats"], new_stats)
    assert all(jax.tree_util.tree_leaves(changed))
    eval_apply = jax.jit(lambda v, x: smoke["model"].apply(v, x, train=False, mutable=["batch_stats"]))
    _, eval_updates = eval_apply(v, images)
    same = jax.tree_util.tree_map(lambda a, b: bool(jnp.all(a == b)), v["batch_stats"], eval_updates["batch_stats"])
    assert all(jax.tree_util.tree_leaves(same))


def test_jit_does_not_retrace_and_gradients_are_finite(smoke):
    model, v = smoke["model"], smoke["variables"]

    @jax.jit
    @chex.assert_max_traces(n=1)
    def loss_and_grad(params, stats, images):
        def loss(p):
            depth, upd = model.apply({"params": p, "batch_stats": stats}, images, train=True, mutable=["batch_stats"])
            return jnp.mean(jnp.abs(depth - 2.0)), upd
        return jax.value_and_grad(loss, has_aux=True)(params)

    for seed in range(3):
        images = jax.random.uniform(jax.random.key(10 + seed), (2, 16, 32, 3))
        (value, _), grads = loss_and_grad(v["params"], v["batch_stats"], images)
        assert np.isfinite(float(value))
        assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
    chex.clear_trace_counter()


# ---------------------------------------------------------------- errors

@pytest.mark.parametrize(
    "images,error,match",
    [
        (np.zeros((16, 32, 3), np.float32), ValueError, r"\(B, H, W, 3\)"),
        (np.zeros((1, 16, 32, 4), np.float32), ValueError, r"\(B, H, W, 3\)"),
        (np.zeros((1, 16, 32, 3), np.uint8), TypeError, "float"),
        (np.zeros((1, 18, 32, 3), np.float32), ValueError, "divisible"),
    ],
)
def test_bad_images_give_clear_errors(smoke, images, error, match):
    with pytest.raises(error, match=match):
        smoke["model"].apply(smoke["variables"], jnp.asarray(images), train=False)


def test_bad_configs_give_clear_errors():
    with pytest.raises(ValueError, match="bottleneck must be 2"):
        ModelConfig(features=(8, 16), bottleneck=64, resolution=(16, 32))
    with pytest.raises(ValueError, match="not divisible"):
        ModelConfig(features=(8, 16), bottleneck=32, resolution=(18, 32))
    with pytest.raises(KeyError, match="unknown model preset"):
        make_model("huge")
    cfg = ModelConfig.from_dict(SMOKE.to_dict())
    assert cfg == SMOKE and isinstance(make_model(cfg), UNet)
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        ModelConfig.from_dict({**SMOKE.to_dict(), "dropout": 0.1})
