"""Every method compiled into one step: runs under jit, no retrace, touches only what it may."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import analytic
from pcal_jax import adapt, metrics, model as model_lib
from experiments.bench.lib import first_moments
from experiments.configs import get_config
from pcal_jax.data import DATA_PRESETS
from pcal_jax.methods import METHODS, get_method
from pcal_jax.protocols import PROTOCOLS, run_protocol

# The smoke sweep's image size and step config (its learning rate aside: data, not part of the
# program), so the steps compiled here are the programs the sweep, ablation and notebook tests
# find in the persistent compilation cache (tests/conftest.py) instead of compiling them again.
H, W, B = DATA_PRESETS["smoke"].height, DATA_PRESETS["smoke"].width, 2
CONFIG = get_config("smoke").adapt.replace(learning_rate=1e-3)
assert CONFIG.batch_size == B


def build(method, model, variables, config, **options):
    """(initial state, compiled step) of ``method`` from one ``make_adapter`` call."""
    adapter = adapt.make_adapter(method, model, config, **options)
    return adapter.init(variables), adapter.step


def box_scene(num, seed=0):
    """(images, depths) of an analytic box room seen from ``num`` positions."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-2.0, -1.6, -1.3]), np.array([2.4, 2.0, 1.2])
    images, depths = [], []
    for _ in range(num):
        cam = rng.uniform(-0.5, 0.5, 3) * [1, 1, 0.3]
        d = analytic.render_box_room(H, W, cam, lo, hi)
        pts = cam + analytic.rays(H, W) * d[..., None]
        images.append(analytic.wall_colour(pts, lo, hi))
        depths.append(d)
    return np.asarray(images, np.float32), np.asarray(depths, np.float32)


@pytest.fixture(scope="module")
def setup():
    model = model_lib.make_model("smoke")
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0))
    images, depths = box_scene(B)
    src_images, src_depths = box_scene(B, seed=1)
    batch = {
        "images": jnp.asarray(images),
        "weights": jnp.ones(B),
        "depths": jnp.asarray(depths),
        "source_images": jnp.asarray(src_images),
        "source_depths": jnp.asarray(src_depths),
    }
    return model, variables, batch


def _leaves_with_paths(tree):
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(tree)}


def inputs_of(method, batch):
    """What the protocols give ``method``'s step: the images, their weights and what it requires."""
    return {k: v for k, v in batch.items() if k in ("images", "weights") + tuple(method.requires)}


def _changed(before, after):
    a, b = _leaves_with_paths(before), _leaves_with_paths(after)
    return {k for k in a if not np.array_equal(a[k], b[k])}


@pytest.mark.parametrize("name", list(METHODS))
def test_step_runs_jitted_without_retrace_and_updates_only_what_it_may(setup, name):
    model, variables, batch = setup
    method = get_method(name)
    batch = inputs_of(method, batch)
    state0, step = build(method, model, variables, CONFIG)
    state1, logs = step(state0, batch, jax.random.PRNGKey(1))
    state2, logs2 = step(state1, batch, jax.random.PRNGKey(2))
    assert step._cache_size() == 1, "the second call retraced"
    for k, v in {**logs, **logs2}.items():
        assert np.isfinite(float(v)), (name, k, v)
    assert int(state2.step) == 2 and int(state2.skipped) == 0

    params_changed = _changed(state0.params, state2.params)
    stats_changed = _changed(state0.batch_stats, state2.batch_stats)
    # The frozen reference never moves.
    assert not _changed(state0.ref_params, state2.ref_params)
    assert not _changed(state0.ref_batch_stats, state2.ref_batch_stats)
    if method.updates == "none":
        assert not params_changed and not stats_changed
    elif method.updates == "bn_stats":
        assert not params_changed and stats_changed
    elif method.updates == "bn_affine":
        assert params_changed and not stats_changed
        for path in params_changed:
            assert "bn" in path.lower() and ("scale" in path or "bias" in path), path
    else:
        assert not stats_changed  # eval-mode BatchNorm keeps the source statistics
        n_params = len(_leaves_with_paths(state0.params))
        assert len(params_changed) > n_params // 2, (name, len(params_changed), n_params)
    # Reset is re-using the initial state: it is untouched by the steps (no donation).
    again, _ = step(state0, batch, jax.random.PRNGKey(1))
    assert not _changed(state1.params, again.params)
    # One NaN pixel: the update is skipped and counted, nothing non-finite enters the state.
    bad = dict(batch, images=batch["images"].at[0, 3, 4, 1].set(jnp.nan))
    after, bad_logs = step(state0, bad, jax.random.PRNGKey(3))
    assert step._cache_size() == 1
    assert int(bad_logs["skipped"]) == int(after.skipped) == (0 if method.updates == "none" else 1), name
    assert not _changed(state0.params, after.params) and not _changed(state0.batch_stats, after.batch_stats)


def _mae(predict, state, images, depths):
    pred = predict(state, jnp.asarray(images))
    return float(np.mean([metrics.depth_metrics(p, jnp.asarray(g))["MAE"] for p, g in zip(pred, depths)]))


def test_gt_training_lowers_the_mae_of_a_scene(setup):
    model, variables, _ = setup
    images, depths = box_scene(4, seed=3)
    method = get_method("gt_training")
    cfg = CONFIG.replace(learning_rate=3e-3, batch_size=4, epochs=40)
    state0, step = build(method, model, variables, cfg)
    predict = adapt.make_predict(model)
    result = run_protocol(
        step, predict, state0, images, np.zeros(4, np.int32), PROTOCOLS["online"], cfg,
        requires=method.requires, depths=depths,
    )
    before, after = _mae(predict, state0, images, depths), _mae(predict, result.state, images, depths)
    assert after < 0.7 * before, (before, after)
    assert result.predictions.shape == (4, H, W) and list(result.eval_indices) == [0, 1, 2, 3]


def test_ours_lowers_its_own_loss_on_a_rendered_scene(setup):
    model, variables, _ = setup
    images, depths = box_scene(B, seed=5)
    # A source network that is wrong about this scene: fitted to its depth scaled by 1.4.
    gt = get_method("gt_training")
    fit_cfg = CONFIG.replace(learning_rate=3e-3)
    state, fit_step = build(gt, model, variables, fit_cfg)
    batch = {"images": jnp.asarray(images), "weights": jnp.ones(B), "depths": jnp.asarray(depths * 1.4)}
    for i in range(30):
        state, _ = fit_step(state, batch, jax.random.PRNGKey(i))
    perturbed = {"params": state.params, "batch_stats": state.batch_stats}

    ours = get_method("ours")
    cfg = CONFIG.replace(learning_rate=1e-3)
    s, step = build(ours, model, perturbed, cfg)
    key = jax.random.PRNGKey(11)  # same key: the loss is compared on the same views and points
    batch = {"images": jnp.asarray(images), "weights": jnp.ones(B)}
    first = None
    for _ in range(8):
        s, logs = step(s, batch, key)
        first = float(logs["loss"]) if first is None else first
    _, last = step(s, batch, key)
    assert float(last["loss"]) < first, (first, float(last["loss"]))


def test_missing_requirement_is_a_clear_error(setup):
    model, variables, batch = setup
    method = get_method("t2net")
    state0, step = build(method, model, variables, CONFIG)
    with pytest.raises(KeyError, match="source_images"):
        step(state0, {"images": batch["images"], "weights": batch["weights"]}, jax.random.PRNGKey(0))
    with pytest.raises(KeyError, match="batch_stats"):
        adapt.make_adapter(method, model, CONFIG).init({"params": variables["params"]})
    with pytest.raises(TypeError, match="AdaptConfig"):
        adapt.make_adapter(method, model, {"learning_rate": 1e-3})


def test_steps_compile_without_ynnpack_fusions_on_cpu_and_compute_the_same(setup):
    """The project's step options (CPU: YNNPACK fusions off) change speed, not the update."""
    if jax.default_backend() != "cpu":
        pytest.skip("the options are CPU-only")
    model, variables, batch = setup
    method = get_method("gt_training")
    state0, ours = build(method, model, variables, CONFIG)
    key = jax.random.PRNGKey(3)
    _, plain = build(method, model, variables, CONFIG, compiler_options={})
    ours_text = ours.lower(state0, batch, key).compile().as_text()
    plain_text = plain.lower(state0, batch, key).compile().as_text()
    assert "__ynn_fusion" not in ours_text
    if "__ynn_fusion" not in plain_text:
        pytest.skip("this XLA emits no YNNPACK fusions by default: nothing to compare")
    a, _ = ours(state0, batch, key)
    b, _ = plain(state0, batch, key)
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    assert adapt.step_compiler_options({"xla_cpu_scheduler_type": "X"}) == {
        **adapt.CPU_TRAINING_COMPILER_OPTIONS, "xla_cpu_scheduler_type": "X"}


def test_rematerialised_network_gives_the_same_update(setup):
    """remat_network trades memory for recomputation; the update must not change.

    gt_training: the cheapest step that differentiates through the network, which is all
    ``remat_network`` wraps (every method's network apply is the same function)."""
    model, variables, batch = setup
    method = get_method("gt_training")
    key = jax.random.PRNGKey(4)
    out = {}
    for remat in (False, True):
        cfg = CONFIG.replace(remat_network=remat)
        state0, step = build(method, model, variables, cfg)
        out[remat], logs = step(state0, batch, key)
        assert np.isfinite(float(logs["loss"]))
    for a, b in zip(jax.tree_util.tree_leaves(out[False].params), jax.tree_util.tree_leaves(out[True].params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    assert _changed(variables["params"], out[True].params)  # the step did update


def test_mixed_precision_step_computes_the_network_in_bfloat16_and_keeps_float32_state(setup):
    """network_dtype="bfloat16": the network's convolutions run in bfloat16 (read off the
    program, so the option is not a no-op), while parameters, statistics, optimiser state and
    loss stay float32; the loss and the update are the float32 step's to bfloat16 precision.

    gt_training: the cheapest step that differentiates through the network (every method's
    network apply is the same function, ``adapt.apply_network``)."""
    model, variables, batch = setup
    method = get_method("gt_training")
    batch = inputs_of(method, batch)
    key = jax.random.PRNGKey(5)
    out = {}
    for dtype in ("float32", "bfloat16"):
        state0, step = build(method, model, variables, CONFIG.replace(network_dtype=dtype))
        text = step.lower(state0, batch, key).as_text()
        convs = [line for line in text.splitlines() if "stablehlo.convolution" in line]
        assert convs and all(("bf16" in line) == (dtype == "bfloat16") for line in convs), dtype
        state, logs = step(state0, batch, key)
        state, _ = step(state, batch, key)
        assert step._cache_size() == 1, "the second call retraced"
        out[dtype] = (state0, state, logs)
    _, mixed, logs = out["bfloat16"]
    for leaf in jax.tree_util.tree_leaves((mixed.params, mixed.batch_stats, mixed.opt_state)):
        assert not jnp.issubdtype(leaf.dtype, jnp.floating) or leaf.dtype == jnp.float32, leaf.dtype
    assert logs["loss"].dtype == jnp.float32
    np.testing.assert_allclose(float(logs["loss"]), float(out["float32"][2]["loss"]), rtol=3e-2)
    # Adam's first moments after two steps: the gradients' direction, to bfloat16 precision.
    a, b = (np.concatenate([np.ravel(m) for m in first_moments(out[d][1])]) for d in ("float32", "bfloat16"))
    assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.98


def test_mixed_precision_running_statistics_keep_float32_precision(setup):
    """apply_network in bfloat16, train mode: the new BatchNorm statistics are float32 and differ
    from the float32 pass's by a small part of what the pass changed them by (0.027 here;
    rounding the statistics to bfloat16 and back gives 0.066 on these values)."""
    model, variables, batch = setup
    rng = np.random.default_rng(0)

    def draw(path, a):  # statistics that bfloat16 cannot hold exactly, as a trained network's
        values = rng.uniform(0.5, 2.0, a.shape) if "var" in jax.tree_util.keystr(path) else rng.normal(0.3, 0.3, a.shape)
        return jnp.asarray(values, jnp.float32)

    old = jax.tree_util.tree_map_with_path(draw, variables["batch_stats"])
    apply = jax.jit(lambda v, x, dtype: adapt.apply_network(model, v, x, dtype=dtype, train=True, mutable=["batch_stats"]),
                    static_argnums=2)
    v = {"params": variables["params"], "batch_stats": old}
    (_, exact), (out, mixed) = (apply(v, batch["images"], d) for d in ("float32", "bfloat16"))
    assert out.dtype == jnp.float32
    worst = 0.0
    for e, m, o in zip(*(jax.tree_util.tree_leaves(t["batch_stats"]) for t in (exact, mixed, {"batch_stats": old}))):
        assert m.dtype == jnp.float32
        worst = max(worst, float(jnp.max(jnp.abs(e - m)) / jnp.max(jnp.abs(e - o))))
    assert worst < 0.045, worst


def _objective_logs(method, model, variables, batch, config, key):
    """``method``'s objective alone (no gradient), jitted: (loss, logs)."""
    from pcal_jax.methods.base import LossInputs

    predict = lambda im: model.apply(variables, im, train=False)
    return jax.jit(lambda k: method.objective(LossInputs(batch=batch, key=k, predict=predict, predict_ref=predict,
                                                         config=config, params=method.params)))(key)


def test_method_params_reach_the_objective(setup):
    """A method's own hyper-parameters come from its entry: zero weights make ours' loss 0.

    (That the adapter hands the entry's parameters to the objective is checked through a step by
    the bn_stats momentum test; here the objective alone, which compiles in a fraction of a step.)"""
    model, variables, batch = setup
    silent = get_method("ours", {"stretch_weight": 0.0, "chamfer_weight": 0.0, "normal_weight": 0.0})
    loss, logs = _objective_logs(silent, model, variables, batch, CONFIG, jax.random.PRNGKey(5))
    assert float(loss) == 0.0 and float(logs["chamfer"]) > 0.0
    with pytest.raises(KeyError, match="no field"):
        get_method("ours", {"chamfer_wieght": 1.0})
    with pytest.raises(KeyError, match="no hyper-parameters"):
        get_method("flip", {"anything": 1})


def test_learning_rate_and_loss_weights_are_data_of_one_program(setup):
    """Steps that differ only in the learning rate or a method's TRACED weights lower to the same
    program (one compile through JAX's cache), and the values still act: Adam's first update is
    lr · ĝ / (|ĝ| + ε) with ĝ the bias-corrected moment, so tripling lr triples every change."""
    model, variables, batch = setup
    key = jax.random.PRNGKey(4)
    texts, deltas = [], {}
    gt_batch = inputs_of(get_method("gt_training"), batch)
    for lr in (1e-3, 3e-3):
        state0, step = build(get_method("gt_training"), model, variables, CONFIG.replace(learning_rate=lr))
        texts.append(step.lower(state0, gt_batch, key).as_text())
        state1, _ = step(state0, gt_batch, key)
        deltas[lr] = jax.tree_util.tree_map(lambda a, b: np.asarray(b, np.float64) - np.asarray(a, np.float64),
                                            state0.params, state1.params)
        assert float(state1.opt_state.inner_states["train"].inner_state.hyperparams["learning_rate"]) == pytest.approx(lr)
    assert texts[0] == texts[1]
    small = np.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(deltas[1e-3])])
    large = np.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(deltas[3e-3])])
    moved = np.abs(small) > 1e-6
    assert moved.mean() > 0.5
    np.testing.assert_allclose(large[moved], 3.0 * small[moved], rtol=2e-3)
    # Ours' three loss weights: one program for every weighting; all zero gives a zero loss.
    lowered, losses_seen = [], []
    for weights in ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)):
        method = get_method("ours", dict(zip(("stretch_weight", "chamfer_weight", "normal_weight"), weights)))
        state0, step = build(method, model, variables, CONFIG)
        assert {k: float(v) for k, v in state0.hyperparams.items()} == dict(
            zip(("stretch_weight", "chamfer_weight", "normal_weight"), weights))
        lowered.append(step.lower(state0, inputs_of(method, batch), key).as_text())
        losses_seen.append(float(step(state0, inputs_of(method, batch), key)[1]["loss"]))
    assert lowered[0] == lowered[1]
    assert losses_seen[0] > 0.0 and losses_seen[1] == 0.0


def test_bn_stats_momentum_is_the_share_of_the_new_statistics(setup):
    """bn_stats with momentum 1 replaces the running statistics by the batch's; 0 keeps them."""
    model, variables, batch = setup
    moved = {}
    for share in (0.0, 1.0):
        method = get_method("bn_stats", {"momentum": share})
        state0, step = build(method, model, variables, CONFIG)
        moved[share] = step(state0, inputs_of(method, batch), jax.random.PRNGKey(0))[0].batch_stats
    assert not _changed(variables["batch_stats"], moved[0.0])
    # Flax's own train-mode statistics with momentum 0 are exactly the batch statistics.
    _, flax_new = model.apply(variables, batch["images"], train=True, mutable=["batch_stats"])
    # Flax's train-mode update is m·old + (1 − m)·batch: the batch statistics are recovered from it.
    m = model.config.bn_momentum
    for new, flax_leaf, old in zip(jax.tree_util.tree_leaves(moved[1.0]),
                                   jax.tree_util.tree_leaves(flax_new["batch_stats"]),
                                   jax.tree_util.tree_leaves(variables["batch_stats"])):
        expected = (np.asarray(flax_leaf) - m * np.asarray(old)) / (1 - m)
        np.testing.assert_allclose(np.asarray(new), expected, rtol=1e-4, atol=1e-5)


def test_a_view_per_loss_gives_each_term_its_own_views(setup):
    # With views.per_loss an image gets 2·N views: Chamfer is the mean over the first N, normal
    # over the other N — checked against chamfer_normal_loss called on those views directly.
    from pcal_jax import losses, stretch, views as views_lib

    model, variables, batch = setup
    cfg = CONFIG.replace(views=dataclasses.replace(CONFIG.views, per_loss=True))
    n = cfg.views.num_views
    assert cfg.views.views_per_image == 2 * n and CONFIG.views.views_per_image == n
    key = jax.random.PRNGKey(5)
    _, logs = _objective_logs(get_method("ours"), model, variables, batch, cfg, key)
    predict = lambda im: model.apply(variables, im, train=False)
    depth = predict(batch["images"])
    key_views, key_points = jax.random.split(key)
    made = dataclasses.replace(cfg.views, num_views=2 * n)

    @jax.jit  # one image's terms over all 2·N views, called directly (one compile for every image)
    def image_terms(kv, kp, image, d):
        size = stretch.scene_size(d, cfg.scene_size)
        v = views_lib.make_views(kv, image, d, made, cfg.scene_size, size=size)
        return losses.chamfer_normal_loss(kp, d, predict(v.images), v.valid, v.rotation, v.translation,
                                          options=cfg.geometry)

    chamfer, normal = [], []
    for i, (kv, kp) in enumerate(zip(jax.random.split(key_views, B), jax.random.split(key_points, B))):
        terms = image_terms(kv, kp, batch["images"][i], depth[i])
        chamfer.append(terms.chamfer[:n].mean())
        normal.append(terms.normal[n:].mean())
    np.testing.assert_allclose(float(logs["chamfer"]), float(np.mean(chamfer)), rtol=1e-4)
    np.testing.assert_allclose(float(logs["normal"]), float(np.mean(normal)), rtol=1e-4)


@pytest.mark.parametrize("updates", ["all", "bn_affine"])
def test_the_optimiser_is_adam_per_leaf_on_one_flat_vector(setup, updates):
    """``make_optimizer`` ravels what a method may update into one vector (a state of a few
    arrays, not one per leaf: XLA:CPU compiles a kernel per leaf op), and its updates are those of
    plain per-leaf Adam + L2 decay on the trainable leaves and exact zeros elsewhere."""
    model, variables, _ = setup
    params = variables["params"]
    config = CONFIG.replace(weight_decay=1e-2)
    optimizer = adapt.make_optimizer(updates, params, config)
    state = optimizer.init(params)
    assert len(jax.tree_util.tree_leaves(state)) <= 8 < len(jax.tree_util.tree_leaves(params))
    labels = adapt._trainable_labels(params, updates)  # the per-leaf reference below
    reference = optax.multi_transform(
        {"train": optax.chain(optax.add_decayed_weights(1e-2), optax.adam(config.learning_rate)),
         "freeze": optax.set_to_zero()}, labels)
    ref_state = reference.init(params)
    rng = np.random.default_rng(0)
    current = params
    for _ in range(3):  # moments and bias correction carried over steps
        grads = jax.tree_util.tree_map(lambda p: jnp.asarray(rng.normal(size=p.shape), p.dtype), params)
        ours, state = jax.jit(optimizer.update)(grads, state, current)
        expected, ref_state = reference.update(grads, ref_state, current)
        for (path, a), b, label in zip(jax.tree_util.tree_leaves_with_path(ours), jax.tree_util.tree_leaves(expected),
                                       jax.tree_util.tree_leaves(labels)):
            if label == "freeze":
                assert not np.any(np.asarray(a)), jax.tree_util.keystr(path)
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6 * config.learning_rate,
                                       err_msg=jax.tree_util.keystr(path))
        current = optax.apply_updates(current, ours)


def test_a_bn_affine_step_computes_no_kernel_gradient(setup):
    """Tent updates BatchNorm's affine parameters only: its compiled step has the convolutions of
    the forwards and of the input gradients, none of the kernel gradients that gt_training (which
    updates everything) has, since the step's finiteness check reads only what it updates."""
    model, variables, batch = setup

    def kernel_gradient_convs(name):
        method = get_method(name)
        state, step = build(method, model, variables, CONFIG)
        text = step.lower(state, inputs_of(method, batch), jax.random.PRNGKey(0)).compile().as_text()
        # A kernel gradient's output has a kernel's dimensions (in whatever order XLA lays them out).
        kernels = {tuple(sorted(np.shape(k))) for k in jax.tree_util.tree_leaves(variables["params"]) if np.ndim(k) == 4}
        shapes = re.findall(r"= f32\[([\d,]+)\]\{[\d,]*\} convolution\(", text)
        return sum(tuple(sorted(int(d) for d in s.split(","))) in kernels for s in shapes)

    assert kernel_gradient_convs("gt_training") >= 5
    assert kernel_gradient_convs("tent") == 0
