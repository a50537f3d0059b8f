"""Every method compiled into one step: runs under jit, no retrace, touches only what it may."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import analytic
from pcal_jax import adapt, metrics, model as model_lib, stretch, warp
from pcal_jax.methods import METHODS, get_method

H, W, B = 16, 32, 2
CONFIG = adapt.AdaptConfig(num_views=2, num_points=64, knn_chunk=64, batch_size=B, learning_rate=1e-3)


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


def _changed(before, after):
    a, b = _leaves_with_paths(before), _leaves_with_paths(after)
    return {k for k in a if not np.array_equal(a[k], b[k])}


@pytest.mark.parametrize("name", list(METHODS))
def test_step_runs_jitted_without_retrace_and_updates_only_what_it_may(setup, name):
    model, variables, batch = setup
    method = get_method(name)
    state0 = adapt.init_state(method, variables, CONFIG)
    step = adapt.make_adapt_step(method, model, CONFIG)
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


def test_nan_images_skip_the_update_and_are_counted(setup):
    model, variables, batch = setup
    method = get_method("gt_training")
    state0 = adapt.init_state(method, variables, CONFIG)
    step = adapt.make_adapt_step(method, model, CONFIG)
    bad = dict(batch, images=batch["images"].at[0, 3, 4, 1].set(jnp.nan))
    state1, logs = step(state0, bad, jax.random.PRNGKey(0))
    assert int(logs["skipped"]) == 1 and int(state1.skipped) == 1
    assert not _changed(state0.params, state1.params)
    for v in _leaves_with_paths(state1.params).values():
        assert np.all(np.isfinite(v))


def test_augmentation_batch_matches_direct_calls():
    images, depths = box_scene(1)
    image, depth = jnp.asarray(images[0]), jnp.asarray(depths[0])
    key = jax.random.PRNGKey(7)
    cfg = CONFIG.replace(num_views=3)
    views = jax.jit(adapt.make_views, static_argnums=3)(key, image, depth, cfg)
    assert views.images.shape == (3, H, W, 3) and views.valid.shape == (3, H, W)
    assert not bool(views.is_stretch.any())  # mean depth of this room lies in [1, 2.5]
    for i, view_key in enumerate(jax.random.split(key, 3)):
        pose_key, _ = jax.random.split(view_key)
        R, t = warp.sample_relative_pose(pose_key, max_translation=cfg.max_translation)
        expected, expected_depth, expected_valid = warp.synthesize_view(image, depth, R, t)
        expected = warp.fill_holes(expected, expected_valid)  # cfg.fill_view_holes
        np.testing.assert_allclose(views.images[i], expected, atol=1e-5)
        np.testing.assert_array_equal(views.valid[i], expected_valid)
        np.testing.assert_allclose(views.rotation[i], R, atol=1e-6)
    # A small room (mean range < δ1) gets stretch views instead, with k in [1/σ, 1/σ²].
    small = depth * 0.3
    views = adapt.make_views(key, image, small, cfg)
    assert bool(views.is_stretch.all())
    assert float(views.k.min()) >= 1 / cfg.sigma - 1e-6 and float(views.k.max()) <= cfg.sigma**-2 + 1e-6
    for i in range(3):
        np.testing.assert_allclose(views.images[i], stretch.stretch_image(image, views.k[i]), atol=1e-5)
        np.testing.assert_allclose(views.rotation[i], np.diag([views.k[i], views.k[i], 1.0]), atol=1e-6)


def test_views_batched_shape_is_b_times_naug():
    images, depths = box_scene(3)
    cfg = CONFIG.replace(num_views=4)
    views = jax.vmap(adapt.make_views, in_axes=(0, 0, 0, None))(
        jax.random.split(jax.random.PRNGKey(0), 3), jnp.asarray(images), jnp.asarray(depths), cfg
    )
    assert views.images.shape == (3, 4, H, W, 3) and views.rotation.shape == (3, 4, 3, 3)


def _mae(predict, state, images, depths):
    pred = predict(state, jnp.asarray(images))
    return float(np.mean([metrics.depth_metrics(p, jnp.asarray(g))["MAE"] for p, g in zip(pred, depths)]))


def test_gt_training_lowers_the_mae_of_a_scene(setup):
    model, variables, _ = setup
    images, depths = box_scene(4, seed=3)
    method = get_method("gt_training")
    cfg = CONFIG.replace(learning_rate=3e-3, batch_size=4, epochs=40)
    state0 = adapt.init_state(method, variables, cfg)
    step = adapt.make_adapt_step(method, model, cfg)
    predict = adapt.make_predict(model)
    result = adapt.run_protocol(
        step, predict, state0, images, np.zeros(4, np.int32), adapt.PROTOCOLS["online"], cfg,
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
    fit_step = adapt.make_adapt_step(gt, model, fit_cfg)
    state = adapt.init_state(gt, variables, fit_cfg)
    batch = {"images": jnp.asarray(images), "weights": jnp.ones(B), "depths": jnp.asarray(depths * 1.4)}
    for i in range(30):
        state, _ = fit_step(state, batch, jax.random.PRNGKey(i))
    perturbed = {"params": state.params, "batch_stats": state.batch_stats}

    ours = get_method("ours")
    cfg = CONFIG.replace(learning_rate=1e-3)
    step = adapt.make_adapt_step(ours, model, cfg)
    s = adapt.init_state(ours, perturbed, cfg)
    key = jax.random.PRNGKey(11)  # same key: the loss is compared on the same views and points
    batch = {"images": jnp.asarray(images), "weights": jnp.ones(B)}
    first = None
    for _ in range(8):
        s, logs = step(s, batch, key)
        first = float(logs["loss"]) if first is None else first
    _, last = step(s, batch, key)
    assert float(last["loss"]) < first, (first, float(last["loss"]))


def test_offline_split_and_padding():
    rng = np.random.default_rng(0)
    adapt_idx, eval_idx = adapt.split_scene(20, 0.05, rng)
    assert len(adapt_idx) == 1 and len(eval_idx) == 19 and not set(adapt_idx) & set(eval_idx)
    adapt_idx, eval_idx = adapt.split_scene(20, 0.10, rng)
    assert len(adapt_idx) == 2
    batches = list(adapt.padded_batches(np.arange(5), 4))
    assert [list(b) for b, _ in batches] == [[0, 1, 2, 3], [4, 4, 4, 4]]
    assert [list(w) for _, w in batches][1] == [1, 0, 0, 0]


def test_missing_requirement_is_a_clear_error(setup):
    model, variables, batch = setup
    method = get_method("t2net")
    step = adapt.make_adapt_step(method, model, CONFIG)
    with pytest.raises(KeyError, match="source_images"):
        step(adapt.init_state(method, variables, CONFIG), {"images": batch["images"], "weights": batch["weights"]},
             jax.random.PRNGKey(0))


def test_steps_compile_without_ynnpack_fusions_on_cpu_and_compute_the_same(setup):
    """The project's step options (CPU: YNNPACK fusions off) change speed, not the update."""
    if jax.default_backend() != "cpu":
        pytest.skip("the options are CPU-only")
    model, variables, batch = setup
    method = get_method("gt_training")
    state0 = adapt.init_state(method, variables, CONFIG)
    key = jax.random.PRNGKey(3)
    ours = adapt.make_adapt_step(method, model, CONFIG)
    plain = adapt.make_adapt_step(method, model, CONFIG, compiler_options={})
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
    """remat_network trades memory for recomputation; the update must not change."""
    model, variables, batch = setup
    method = get_method("ours")
    key = jax.random.PRNGKey(4)
    out = {}
    for remat in (False, True):
        cfg = CONFIG.replace(remat_network=remat)
        state0 = adapt.init_state(method, variables, cfg)
        out[remat], logs = adapt.make_adapt_step(method, model, cfg)(state0, batch, key)
        assert np.isfinite(float(logs["loss"]))
    for a, b in zip(jax.tree_util.tree_leaves(out[False].params), jax.tree_util.tree_leaves(out[True].params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    assert _changed(variables["params"], out[True].params)  # the step did update
