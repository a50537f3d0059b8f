"""Pano stretch against the stretch law on analytic box rooms (the scene scaled by k really rendered)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import analytic
from pcal_jax import sphere, stretch

H, W = 32, 64


def smooth_image(height=H, width=W):
    r = sphere.pixel_rays(height, width)
    return 0.5 + 0.4 * jnp.sin(r @ jnp.array([[1.2, -0.5, 0.3], [0.4, 0.9, -1.1], [-0.8, 0.2, 1.5]]).T)


def test_k_one_is_identity():
    image = jax.random.uniform(jax.random.PRNGKey(0), (H, W, 3))
    depth = jax.random.uniform(jax.random.PRNGKey(1), (H, W), minval=1, maxval=5)
    np.testing.assert_allclose(stretch.stretch_image(image, 1.0), image, atol=1e-4)
    np.testing.assert_allclose(stretch.stretch_depth(depth, 1.0), depth, rtol=1e-4)


def test_k_then_inverse_returns_the_image_away_from_poles():
    image = smooth_image()
    back = stretch.stretch_image(stretch.stretch_image(image, 1.3), 1 / 1.3)
    err = np.abs(np.asarray(back - image))[H // 4 : -H // 4]
    assert err.max() < 0.02, err.max()


def test_point_law():
    # A point at horizontal distance rho and height h appears at the latitude of (k rho, h).
    rho, h, k = 2.0, -1.1, 1.6
    v_after = np.arctan2(-h, k * rho)
    np.testing.assert_allclose(stretch.source_latitude(jnp.float32(v_after), k), np.arctan2(-h, rho), atol=1e-6)


@pytest.mark.parametrize("k", [0.64, 0.8, 1.25, 1.5625])
def test_stretch_of_a_render_is_the_render_of_the_scaled_room(k):
    lo, hi, cam = np.array([-2.0, -1.5, -1.4]), np.array([3.0, 2.5, 1.3]), np.zeros(3)
    depth = jnp.asarray(analytic.render_box_room(H, W, cam, lo, hi))
    scale = np.array([k, k, 1.0])
    expected = analytic.render_box_room(H, W, cam, lo * scale, hi * scale)
    got = np.asarray(jax.jit(stretch.stretch_depth)(depth, k))
    rel = np.abs(got - expected) / expected
    # Bilinear interpolation of range across the kinks at wall edges: a few % at worst.
    assert np.median(rel) < 2e-3, np.median(rel)
    assert np.percentile(rel, 95) < 0.03, np.percentile(rel, 95)
    # Image: a colour painted on the walls moves with them.
    points = analytic.rays(H, W) * analytic.render_box_room(H, W, cam, lo, hi)[..., None]
    image = jnp.asarray(analytic.wall_colour(points, lo, hi), jnp.float32)
    scaled_points = analytic.rays(H, W) * expected[..., None]
    expected_image = analytic.wall_colour(scaled_points / scale, lo, hi)
    err = np.abs(np.asarray(stretch.stretch_image(image, k)) - expected_image)
    assert np.median(err) < 0.01, np.median(err)


def test_per_sample_k_under_vmap_and_jit():
    depth = jnp.asarray(analytic.render_box_room(H, W, np.zeros(3), -np.ones(3) * 2, np.ones(3) * 2))
    ks = jnp.array([0.8, 1.0, 1.25])
    batched = jax.jit(jax.vmap(stretch.stretch_depth, in_axes=(None, 0)))(depth, ks)
    for i, k in enumerate(ks):
        np.testing.assert_allclose(batched[i], stretch.stretch_depth(depth, k), rtol=1e-5)


def test_invalid_depth_stays_invalid():
    depth = jnp.ones((H, W)) * 3.0
    depth = depth.at[:, 10:20].set(0.0)
    out = stretch.stretch_depth(depth, 1.2)
    assert np.all(np.asarray(out)[:, 11:19] == 0)
    assert np.all(np.asarray(out)[:, 25:60] > 0)


def test_gradients_are_finite_at_u0_and_at_the_poles():
    # H odd/W odd puts pixel centres on u = 0 and close to the poles.
    image = smooth_image(17, 33)
    depth = jnp.ones((17, 33)) * 2.0

    def f(k, im, d):
        return stretch.stretch_image(im, k).sum() + stretch.stretch_depth(d, k).sum()

    grads = jax.grad(f, argnums=(0, 1, 2))(jnp.float32(1.3), image, depth)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    assert float(grads[0]) != 0.0


def test_bad_input():
    with pytest.raises(ValueError, match="scalar"):
        stretch.stretch_image(jnp.zeros((H, W, 3)), jnp.ones(2))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        stretch.stretch_depth(jnp.zeros((H, W, 1)), 1.2)


def test_stretch_transform_moves_points_like_the_stretch():
    p = jnp.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(stretch.stretch_transform(1.5) @ p, [1.5, -3.0, 0.5])


# ------------------------------------------------------------------ bad input (issue #20)

STRETCHES = {
    "stretch_image": lambda k: stretch.stretch_image(jnp.ones((H, W, 3)), k),
    "stretch_depth": lambda k: stretch.stretch_depth(jnp.ones((H, W)), k),
    "stretch_transform": stretch.stretch_transform,
}


@pytest.mark.parametrize("name", sorted(STRETCHES))
@pytest.mark.parametrize("k", ["0.5", "abc", None, True, np.bool_(False), 1 + 2j, jnp.array(True), np.array(["1.2"])])
def test_non_numeric_k_is_a_type_error(name, k):
    with pytest.raises(TypeError, match=rf"{name}: stretch factor k must be a real number"):
        STRETCHES[name](k)


@pytest.mark.parametrize("name", sorted(STRETCHES))
@pytest.mark.parametrize("k, shown", [(0.0, "0.0"), (-1.2, "-1.2"), (float("nan"), "nan"), (float("inf"), "inf"),
                                      (jnp.float32(-0.5), "-0.5")])
def test_k_must_be_finite_and_positive_when_eager(name, k, shown):
    with pytest.raises(ValueError, match=rf"{name}: stretch factor k must be finite and > 0, got k = {shown}"):
        STRETCHES[name](k)


def test_k_values_are_not_checked_under_jit_or_vmap():
    image, depth = smooth_image(), jnp.full((H, W), 2.0)
    # Documented: a NaN k passes through as NaN; k <= 0 gives a meaningless panorama, no error.
    assert np.isnan(np.asarray(jax.jit(stretch.stretch_image)(image, jnp.nan))).all()
    assert np.isnan(np.asarray(jax.jit(stretch.stretch_depth)(depth, jnp.nan))).all()
    assert np.isnan(np.asarray(jax.jit(stretch.stretch_transform)(jnp.nan))[:2, :2].diagonal()).all()
    assert jax.jit(stretch.stretch_image)(image, 0.0).shape == image.shape
    out = jax.vmap(stretch.stretch_depth, in_axes=(None, 0))(depth, jnp.array([1.0, -1.0]))
    assert out.shape == (2, H, W)
    # Static checks hold under jit: type and rank.
    with pytest.raises(ValueError, match="scalar"):
        jax.jit(stretch.stretch_transform)(jnp.ones(2))
    with pytest.raises(TypeError, match="real number"):
        jax.jit(stretch.stretch_image)(image, jnp.array(True))


def test_stretch_transform_refuses_a_vector_k():
    # Before: diag of a (3, 2) stack silently returned a 2-vector.
    with pytest.raises(ValueError, match=r"stretch_transform: stretch factor k must be a scalar .*got shape \(2,\)"):
        stretch.stretch_transform(jnp.array([1.2, 0.8]))
    np.testing.assert_array_equal(stretch.stretch_transform(2), np.diag([2.0, 2.0, 1.0]))  # integers are numbers


@pytest.mark.parametrize("bad, what", [(-0.5, "1 negative"), (np.nan, "1 NaN"), (np.inf, r"1 \+inf")])
def test_stretch_depth_refuses_bad_ranges_eagerly(bad, what):
    depth = jnp.full((H, W), 3.0).at[:, 10:20].set(0.0).at[4, 30].set(bad)
    with pytest.raises(ValueError, match=rf"stretch_depth: depth must be a range map .*>= 0 \(0 marks an invalid pixel\), got {what}.*\(4, 30\)"):
        stretch.stretch_depth(depth, 1.2)
    # Under jit it is not checked (documented): no error; a negative/NaN pixel counts as invalid.
    out = np.asarray(jax.jit(stretch.stretch_depth)(depth, 1.0))
    assert out.shape == (H, W)
    if not np.isinf(bad):
        assert out[4, 30] == 0.0
