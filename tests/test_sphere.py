"""Geometry core against hand-derived values and brute force (DESIGN.md §2 conventions)."""

import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from pcal_jax import sphere

H, W = 16, 32


def test_pixel_centres_follow_the_convention():
    u, v = sphere.pixel_lonlat(H, W)
    np.testing.assert_allclose(u[0, 0], -np.pi + np.pi / W, rtol=1e-6)
    np.testing.assert_allclose(u[0, W - 1], np.pi - np.pi / W, rtol=1e-6)
    np.testing.assert_allclose(v[0, 0], -np.pi / 2 + np.pi / (2 * H), rtol=1e-6)
    assert v[H - 1, 0] > 0  # bottom rows are below the horizon


def test_axes():
    rays = np.asarray(sphere.pixel_rays(H, W))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    # Centre column (between W/2-1 and W/2) at the horizon looks along +y.
    forward = rays[H // 2 - 1 : H // 2 + 1, W // 2 - 1 : W // 2 + 1].mean(axis=(0, 1))
    np.testing.assert_allclose(forward / np.linalg.norm(forward), [0, 1, 0], atol=1e-6)
    # Moving right turns toward +x; the top row looks up, the bottom row down.
    assert rays[H // 2, 3 * W // 4, 0] > 0.99
    assert rays[0, 0, 2] > 0.98 and rays[H - 1, 0, 2] < -0.98


def test_pixel_ray_pixel_round_trip():
    rays = sphere.pixel_rays(H, W)
    xy, rng = jax.jit(sphere.points_to_pixels, static_argnums=(1, 2))(rays * 3.0, H, W)
    ys, xs = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(xy[..., 0], xs, atol=2e-4)
    np.testing.assert_allclose(xy[..., 1], ys, atol=2e-4)
    np.testing.assert_allclose(rng, 3.0, rtol=1e-6)


def test_depth_points_depth_round_trip():
    depth = jax.random.uniform(jax.random.PRNGKey(0), (H, W), minval=0.5, maxval=9.0)
    points = sphere.depth_to_points(depth)
    xy, rng = sphere.points_to_pixels(points, H, W)
    np.testing.assert_allclose(rng, depth, rtol=1e-5)
    back = sphere.sample(rng, xy, mode="nearest")
    np.testing.assert_allclose(back, depth, rtol=1e-5)


def test_sample_integer_pixels_return_pixels():
    image = jax.random.uniform(jax.random.PRNGKey(1), (H, W, 3))
    ys, xs = jnp.mgrid[0:H, 0:W].astype(jnp.float32)
    xy = jnp.stack([xs, ys], axis=-1)
    sample = jax.jit(sphere.sample, static_argnames="mode")
    np.testing.assert_allclose(sample(image, xy), image, atol=1e-6)
    np.testing.assert_allclose(sample(image, xy, mode="nearest"), image, atol=0)
    np.testing.assert_allclose(sample(image[..., 0], xy), image[..., 0], atol=1e-6)


def test_sample_wraps_across_the_seam_and_clamps_latitude():
    image = jax.random.uniform(jax.random.PRNGKey(2), (H, W))
    seam = sphere.sample(image, jnp.array([[-0.5, 3.0], [W - 0.5, 3.0], [W - 0.25, 3.0]]))
    expected = 0.5 * (image[3, 0] + image[3, W - 1])
    np.testing.assert_allclose(seam[0], expected, atol=1e-6)
    np.testing.assert_allclose(seam[1], expected, atol=1e-6)
    np.testing.assert_allclose(seam[2], 0.25 * image[3, W - 1] + 0.75 * image[3, 0], atol=1e-6)
    clamped = sphere.sample(image, jnp.array([[4.0, -3.0], [4.0, H + 5.0]]))
    np.testing.assert_allclose(clamped, [image[0, 4], image[H - 1, 4]], atol=1e-6)
    # A whole period of shift returns the same values.
    np.testing.assert_allclose(
        sphere.sample(image, jnp.array([[2.3, 5.6]])), sphere.sample(image, jnp.array([[2.3 + 2 * W, 5.6]])), atol=1e-5
    )


@pytest.mark.parametrize("x", [5.3, -0.3, W - 0.7])  # interior, and both sides of the seam
def test_sample_gradients(x):
    image = jax.random.uniform(jax.random.PRNGKey(3), (H, W, 2))
    xy = jnp.array([[x, 6.4], [x + 1.1, 2.7]])
    check_grads(lambda im, c: sphere.sample(im, c), (image, xy), order=1, modes=["rev"], atol=1e-2, rtol=1e-2)


def test_sample_rejects_bad_rank():
    with pytest.raises(ValueError, match="panorama"):
        sphere.sample(jnp.zeros((2, H, W, 3)), jnp.zeros((1, 2)))
    with pytest.raises(ValueError, match="mode"):
        sphere.sample(jnp.zeros((H, W)), jnp.zeros((1, 2)), mode="cubic")


def test_rays_to_lonlat_gradient_is_finite_at_the_poles_and_origin():
    for p in ([0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]):
        g = jax.grad(lambda q: sum(sphere.rays_to_lonlat(q)))(jnp.array(p))
        assert np.all(np.isfinite(g)), p
        g = jax.grad(lambda q: sphere.points_to_pixels(q, H, W)[1])(jnp.array(p))
        assert np.all(np.isfinite(g)), p


def test_rotation_matrix_is_a_rotation_with_documented_axes():
    R = np.asarray(sphere.rotation_matrix(0.3, -0.2, 0.7))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    # yaw: the forward axis points at longitude u = yaw (to the right for yaw > 0).
    forward = np.asarray(sphere.rotation_matrix(0.4)) @ [0, 1, 0]
    np.testing.assert_allclose(forward, [np.sin(0.4), np.cos(0.4), 0], atol=1e-6)
    # pitch > 0 looks up; roll > 0 turns the up axis toward +x.
    assert (np.asarray(sphere.rotation_matrix(0.0, 0.3)) @ [0, 1, 0])[2] > 0
    assert (np.asarray(sphere.rotation_matrix(0.0, 0.0, 0.3)) @ [0, 0, 1])[0] > 0


def test_rotate_by_whole_columns_equals_roll():
    image = jax.random.uniform(jax.random.PRNGKey(4), (H, W, 3))
    for n in (1, 5, -3):
        rotated = sphere.rotate(image, sphere.rotation_matrix(2 * np.pi * n / W))
        # Yaw turns the camera right, so column x now shows what column x + n showed.
        np.testing.assert_allclose(rotated, jnp.roll(image, -n, axis=1), atol=1e-4)


def test_rotate_then_inverse_is_identity_for_smooth_panoramas():
    # A smooth function of direction, so resampling error is small and measurable.
    rays = sphere.pixel_rays(32, 64)
    image = 0.5 + 0.5 * jnp.sin(rays @ jnp.array([1.5, -0.7, 2.0]))
    R = sphere.rotation_matrix(0.7, 0.3, -0.2)
    back = sphere.rotate(sphere.rotate(image, R), R.T)
    err = np.abs(np.asarray(back - image))[4:-4]  # away from the clamped poles
    assert err.max() < 0.05, err.max()


def test_rotate_matches_the_direction_function():
    # rotate(f)(d) must equal f(R d) for a function defined on directions.
    rays = sphere.pixel_rays(32, 64)
    a = jnp.array([0.3, 1.2, -0.8])
    image = jnp.cos(rays @ a)
    R = sphere.rotation_matrix(-1.1, 0.25, 0.4)
    expected = jnp.cos((rays @ R.T) @ a)
    np.testing.assert_allclose(sphere.rotate(image, R)[3:-3], expected[3:-3], atol=0.03)


def test_flip_is_the_mirror_u_to_minus_u():
    rays = sphere.pixel_rays(H, W)
    image = rays[..., 0]  # x component is odd in u
    np.testing.assert_allclose(sphere.flip(image), -image, atol=1e-6)
    np.testing.assert_allclose(sphere.flip(sphere.flip(image)), image)


def test_jitted_functions_do_not_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def rotated(pano, yaw):
        return sphere.rotate(pano, sphere.rotation_matrix(yaw))

    chex.clear_trace_counter()
    image = jnp.ones((H, W, 3))
    rotated(image, 0.1)
    rotated(image * 2, 0.5)  # same shapes, new values: no second trace


# ------------------------------------------------------------------ bad input (issue #20)


def test_flip_mirrors_each_panorama_of_a_batch():
    batch = jax.random.uniform(jax.random.PRNGKey(5), (3, H, W, 3))
    out = sphere.flip(batch)
    for i in range(3):
        np.testing.assert_array_equal(out[i], sphere.flip(batch[i]))
        np.testing.assert_array_equal(out[i], batch[i, :, ::-1])  # mirrored, not upside down
    np.testing.assert_array_equal(jax.jit(sphere.flip)(batch), out)
    for shape in ((W,), (1, 2, H, W, 3)):
        with pytest.raises(ValueError, match=r"flip: pano must be .*\(H, W, C\).*got shape " + re.escape(str(shape))):
            sphere.flip(jnp.zeros(shape))


def test_rotate_takes_a_batch_and_refuses_other_ranks():
    R = sphere.rotation_matrix(0.4, 0.1, -0.2)
    images = jax.random.uniform(jax.random.PRNGKey(6), (2, H, W, 3))
    depths = jax.random.uniform(jax.random.PRNGKey(7), (2, H, W, 1), minval=1.0, maxval=4.0)
    out = sphere.rotate(images, R)
    out_depth = sphere.rotate(depths, R, mode="nearest")
    assert out.shape == images.shape and out_depth.shape == depths.shape
    for i in range(2):
        np.testing.assert_allclose(out[i], sphere.rotate(images[i], R), atol=1e-6)
        np.testing.assert_array_equal(out_depth[i, ..., 0], sphere.rotate(depths[i, ..., 0], R, mode="nearest"))
    for shape in ((W,), (1, 2, H, W, 3)):
        with pytest.raises(ValueError, match=r"rotate: pano must be .*got shape " + re.escape(str(shape))):
            sphere.rotate(jnp.zeros(shape), R)


def test_depth_to_points_takes_a_stack_and_refuses_other_ranks():
    depths = jax.random.uniform(jax.random.PRNGKey(8), (3, H, W), minval=0.5, maxval=5.0)
    points = sphere.depth_to_points(depths)
    assert points.shape == (3, H, W, 3)
    for i in range(3):
        np.testing.assert_array_equal(points[i], sphere.depth_to_points(depths[i]))
    with pytest.raises(ValueError, match=r"depth_to_points: depth must be a range map \(H, W\).*got shape \(2, 3, 16, 32\)"):
        sphere.depth_to_points(jnp.ones((2, 3, H, W)))
    with pytest.raises(ValueError, match=r"got shape \(16,\)"):
        sphere.depth_to_points(jnp.ones((H,)))


@pytest.mark.parametrize("coords", [2, 4])
def test_points_need_three_coordinates(coords):
    with pytest.raises(ValueError, match=rf"points_to_pixels: points must be \(\.\.\., 3\).*got shape \(5, {coords}\)"):
        sphere.points_to_pixels(jnp.ones((5, coords)), H, W)
    with pytest.raises(ValueError, match=rf"rays_to_lonlat: points must be \(\.\.\., 3\).*\(5, {coords}\)"):
        sphere.rays_to_lonlat(jnp.ones((5, coords)))
    with pytest.raises(ValueError, match=r"points must be"):  # static: under jit too
        jax.jit(sphere.points_to_pixels, static_argnums=(1, 2))(jnp.ones((5, coords)), H, W)
    with pytest.raises(ValueError, match=r"sample: xy must be \(\.\.\., 2\).*got shape \(5, 3\)"):
        sphere.sample(jnp.zeros((H, W)), jnp.ones((5, 3)))


@pytest.mark.parametrize("bad, what", [(-0.5, "1 negative"), (np.nan, "1 NaN"), (np.inf, r"1 \+inf")])
def test_depth_to_points_refuses_bad_ranges_eagerly(bad, what):
    depth = jnp.full((H, W), 2.0).at[3, 4].set(0.0).at[5, 6].set(bad)
    with pytest.raises(ValueError, match=rf"depth_to_points: depth must be .*>= 0.*got {what}.*first at index \(5, 6\)"):
        sphere.depth_to_points(depth)
    with pytest.raises(ValueError, match="depth"):
        sphere.depth_to_points(np.asarray(depth)[None])  # a stack is checked too
    # Under jit the value is not checked (documented): no error, the range passes through.
    points = np.asarray(jax.jit(sphere.depth_to_points)(depth))
    if np.isnan(bad):
        assert np.isnan(points[5, 6]).all() and np.isfinite(np.delete(points.reshape(-1, 3), 5 * W + 6, 0)).all()
    else:
        np.testing.assert_allclose(points[5, 6], np.asarray(sphere.pixel_rays(H, W))[5, 6] * bad)
    np.testing.assert_array_equal(points[3, 4], 0.0)  # 0 is a valid "invalid" marker


BAD_ROTATIONS = [
    (np.full((3, 3), np.nan), "must be finite"),
    (np.eye(3) * 2.0, r"must be a rotation \(orthonormal with det \+1.*max \|RᵀR − I\| = 3"),
    (np.diag([1.0, 1.0, -1.0]), r"must be a rotation .*det = -1"),  # a reflection
    (np.zeros((3, 3)), "must be a rotation"),  # singular
    (np.diag([1.3, 1.3, 1.0]), "must be a rotation"),  # a stretch is not a rotation
]


@pytest.mark.parametrize("rotation, message", BAD_ROTATIONS)
def test_rotate_refuses_a_matrix_that_is_not_a_rotation_eagerly(rotation, message):
    image = jax.random.uniform(jax.random.PRNGKey(9), (H, W, 3))
    with pytest.raises(ValueError, match=r"rotate: rotation " + message):
        sphere.rotate(image, jnp.asarray(rotation, jnp.float32))
    # Under jit the values are not checked (documented); a NaN rotation gives NaN pixels.
    out = jax.jit(sphere.rotate)(image, jnp.asarray(rotation, jnp.float32))
    assert out.shape == image.shape
    if np.isnan(rotation).any():
        assert np.isnan(np.asarray(out)).all()


def test_rotate_shape_and_dtype_checks_hold_under_jit():
    image = jnp.zeros((H, W, 3))
    for shape in ((3,), (2, 3, 3), (4, 4)):
        with pytest.raises(ValueError, match=r"rotate: rotation must be a \(3, 3\) matrix, got shape " + re.escape(str(shape))):
            jax.jit(sphere.rotate)(image, jnp.zeros(shape))
    # Tolerance: float32 rotations pass, 1e-3 off does not.
    sphere.rotate(image, sphere.rotation_matrix(2.9, -0.4, 1.3))
    with pytest.raises(ValueError, match="must be a rotation"):
        sphere.rotate(image, sphere.rotation_matrix(0.3) * 1.001)
    # An integer image would come back as floats in [0, 255] (bilinear): refused; nearest is exact.
    q = (jax.random.uniform(jax.random.PRNGKey(10), (H, W, 3)) * 255).astype(jnp.uint8)
    R = sphere.rotation_matrix(0.5)
    with pytest.raises(TypeError, match=r"rotate: pano must be floating point .*got dtype uint8"):
        sphere.rotate(q, R)
    with pytest.raises(TypeError, match="uint8"):
        jax.jit(sphere.rotate)(q, R)
    nearest = sphere.rotate(q, R, mode="nearest")
    assert nearest.dtype == jnp.uint8
    np.testing.assert_array_equal(nearest, sphere.rotate(q.astype(jnp.float32), R, mode="nearest"))
