"""The augmentation batch: synthetic views against direct calls of the geometry they are made of."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax import stretch, warp
from pcal_jax.stretch import SceneSizeRule
from pcal_jax.views import ViewConfig, make_views
from test_adapt import H, W, box_scene

RULE = SceneSizeRule()


@pytest.mark.parametrize("fill_holes", [False, True])
def test_augmentation_batch_matches_direct_calls(fill_holes):
    images, depths = box_scene(1)
    image, depth = jnp.asarray(images[0]), jnp.asarray(depths[0])
    key = jax.random.PRNGKey(7)
    cfg = ViewConfig(num_views=3, fill_holes=fill_holes)
    views = jax.jit(make_views, static_argnums=(3, 4))(key, image, depth, cfg, RULE)
    assert views.images.shape == (3, H, W, 3) and views.valid.shape == (3, H, W)
    assert not bool(views.is_stretch.any())  # mean depth of this room lies in [1, 2.5]

    @jax.jit  # the direct calls, compiled once for the three views (eager dispatch is slower)
    def direct(view_key):
        pose_key, _ = jax.random.split(view_key)
        R, t = warp.sample_relative_pose(pose_key, max_translation=cfg.max_translation)
        expected, expected_depth, expected_valid = warp.synthesize_view(image, depth, R, t)
        if fill_holes:
            expected = warp.fill_holes(expected, expected_valid)
        return R, expected, expected_depth, expected_valid

    for i, view_key in enumerate(jax.random.split(key, 3)):
        R, expected, expected_depth, expected_valid = direct(view_key)
        np.testing.assert_allclose(views.images[i], expected, atol=1e-5)
        np.testing.assert_array_equal(views.valid[i], expected_valid)
        np.testing.assert_allclose(views.rotation[i], R, atol=1e-6)
        np.testing.assert_allclose(views.splat_depth[i], expected_depth, atol=1e-5)
    # A small room (mean range < δ1) gets stretch views instead, with k in [1/σ, 1/σ²].
    small = depth * 0.3
    views_of = jax.jit(make_views, static_argnums=(3, 4))
    views = views_of(key, image, small, cfg, RULE)
    assert bool(views.is_stretch.all())
    assert float(views.k.min()) >= 1 / RULE.sigma - 1e-6 and float(views.k.max()) <= RULE.sigma**-2 + 1e-6
    for i in range(3):
        np.testing.assert_allclose(views.images[i], stretch.stretch_image(image, views.k[i]), atol=1e-5)
        np.testing.assert_allclose(views.rotation[i], np.diag([views.k[i], views.k[i], 1.0]), atol=1e-6)
    # Without a rule every view is a rigid warp, whatever the scene's size.
    rigid = views_of(key, image, small, cfg, None)
    assert not bool(rigid.is_stretch.any()) and np.allclose(np.asarray(rigid.k), 1.0)
    # A precomputed decision is the rule's own.
    given = jax.jit(lambda d, size: make_views(key, image, d, cfg, RULE, size=size))(small, stretch.scene_size(small, RULE))
    np.testing.assert_array_equal(np.asarray(given.images), np.asarray(views.images))


def test_views_batched_shape_is_b_times_naug():
    images, depths = box_scene(3)
    cfg = ViewConfig(num_views=4)
    views = jax.jit(jax.vmap(lambda k, im, d: make_views(k, im, d, cfg, RULE)))(
        jax.random.split(jax.random.PRNGKey(0), 3), jnp.asarray(images), jnp.asarray(depths)
    )
    assert views.images.shape == (3, 4, H, W, 3) and views.rotation.shape == (3, 4, 3, 3)


def test_view_config_rejects_bad_values():
    for bad in ({"num_views": -1}, {"num_views": 2.5}, {"max_translation": float("nan")}, {"splat_max_depth": -1.0}):
        with pytest.raises(ValueError, match="ViewConfig"):
            ViewConfig(**bad)
    with pytest.raises(ValueError, match="num_views >= 1"):
        make_views(jax.random.PRNGKey(0), jnp.zeros((H, W, 3)), jnp.ones((H, W)), ViewConfig(num_views=0))
