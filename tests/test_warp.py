"""View synthesis against a box room rendered directly at the target pose."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import analytic
from pcal_jax import sphere, warp

H, W = 32, 64
LO, HI = np.array([-2.5, -2.0, -1.4]), np.array([3.0, 2.5, 1.3])


def render(camera, rotation=None, height=H, width=W):
    """(image, depth) of the analytic room, colour painted on the walls."""
    depth = analytic.render_box_room(height, width, camera, LO, HI, rotation=rotation)
    r = analytic.rays(height, width)
    if rotation is not None:
        r = r @ np.asarray(rotation).T
    points = camera + r * depth[..., None]
    return jnp.asarray(analytic.wall_colour(points, LO, HI), jnp.float32), jnp.asarray(depth)


@pytest.fixture(scope="module")
def synthesize():
    return jax.jit(warp.synthesize_view)


def test_identity_pose_returns_the_input(synthesize):
    image, depth = render(np.zeros(3))
    out_image, out_depth, valid = synthesize(image, depth, jnp.eye(3), jnp.zeros(3))
    assert bool(valid.all())
    np.testing.assert_allclose(out_depth, depth, rtol=1e-4)
    np.testing.assert_allclose(out_image, image, atol=1e-4)


@pytest.mark.parametrize("yaw", [0.0, 1.1])
def test_synthesized_view_matches_the_render_at_the_new_pose(synthesize, yaw):
    cam_a = np.array([0.2, -0.1, 0.0])
    t = np.array([0.4, -0.3, 0.2])  # new camera at cam_a + t, both upright frames aligned with the world
    R = np.asarray(sphere.rotation_matrix(yaw))
    image_a, depth_a = render(cam_a)
    image_b, depth_b = render(cam_a + t, rotation=R)
    out_image, out_depth, valid = synthesize(image_a, depth_a, jnp.asarray(R), jnp.asarray(t, jnp.float32))
    valid = np.asarray(valid)
    assert valid.mean() > 0.9, valid.mean()
    rel = np.abs(np.asarray(out_depth) - np.asarray(depth_b))[valid] / np.asarray(depth_b)[valid]
    colour = np.abs(np.asarray(out_image) - np.asarray(image_b))[valid]
    # Splatting blurs by about a pixel; errors concentrate where walls meet.
    assert np.median(rel) < 0.01, f"median relative depth error {np.median(rel):.4f}"
    assert np.percentile(rel, 90) < 0.05, f"90th percentile relative depth error {np.percentile(rel, 90):.4f}"
    assert np.median(colour) < 0.02, f"median colour error {np.median(colour):.4f}"


def test_invalid_source_pixels_are_not_splatted(synthesize):
    image, depth = render(np.zeros(3))
    depth = depth.at[:, :].set(0.0)
    out_image, out_depth, valid = synthesize(image, depth, jnp.eye(3), jnp.zeros(3))
    assert not bool(valid.any())
    assert float(jnp.abs(out_image).max()) == 0.0 and float(out_depth.max()) == 0.0


def test_splatting_wraps_in_x(synthesize):
    # A yaw of exactly one column moves every splat across the seam without loss.
    image, depth = render(np.zeros(3))
    R = sphere.rotation_matrix(2 * np.pi / W)
    out_image, out_depth, valid = synthesize(image, depth, R, jnp.zeros(3))
    assert bool(valid.all())
    np.testing.assert_allclose(out_depth, jnp.roll(depth, -1, axis=1), rtol=1e-3)


def test_backward_warp_matches_the_render_at_the_new_pose():
    cam_a, t = np.zeros(3), np.array([-0.3, 0.5, 0.1])
    R = np.asarray(sphere.rotation_matrix(-0.6))
    image_a, _ = render(cam_a)
    image_b, depth_b = render(cam_a + t, rotation=R)
    warped, valid = jax.jit(warp.backward_warp)(image_a, depth_b, jnp.asarray(R), jnp.asarray(t, jnp.float32))
    assert bool(valid.all())
    err = np.abs(np.asarray(warped - image_b))
    assert np.median(err) < 0.01, np.median(err)


def test_gradients_wrt_image_depth_and_pose_are_finite_and_nonzero():
    image, depth = render(np.zeros(3), height=16, width=32)

    def f(im, d, yaw, t):
        out_image, out_depth, _ = warp.synthesize_view(im, d, sphere.rotation_matrix(yaw), t)
        return (out_image**2).sum() + out_depth.sum()

    grads = jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))(image, depth, jnp.float32(0.3), jnp.array([0.1, 0.2, -0.1]))
    for g in grads:
        g = np.asarray(g)
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 0


def test_no_retrace_across_poses():
    image, depth = render(np.zeros(3), height=16, width=32)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key):
        R, t = warp.sample_relative_pose(key)
        return warp.synthesize_view(image, depth, R, t)

    chex.clear_trace_counter()
    step(jax.random.PRNGKey(0))
    step(jax.random.PRNGKey(1))


def test_sample_relative_pose_ranges():
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    R, t = jax.vmap(lambda k: warp.sample_relative_pose(k, max_translation=0.5))(keys)
    assert R.shape == (256, 3, 3) and t.shape == (256, 3)
    assert float(jnp.abs(t).max()) <= 0.5 and float(jnp.abs(t).max()) > 0.4
    np.testing.assert_allclose(R[:, 2, 2], 1.0, atol=1e-6)  # upright


def test_bad_shapes():
    with pytest.raises(ValueError, match="same size"):
        warp.synthesize_view(jnp.zeros((H, W, 3)), jnp.zeros((H, W + 1)), jnp.eye(3), jnp.zeros(3))
    with pytest.raises(ValueError, match="rotation"):
        warp.synthesize_view(jnp.zeros((H, W, 3)), jnp.zeros((H, W)), jnp.eye(4), jnp.zeros(3))


def test_fill_holes_keeps_valid_pixels_and_fills_from_neighbours():
    image = jax.random.uniform(jax.random.PRNGKey(0), (16, 32, 3))
    valid = jnp.ones((16, 32), bool).at[5:7, 10:13].set(False).at[0, 31].set(False)
    filled = jax.jit(warp.fill_holes)(image, valid)
    np.testing.assert_array_equal(np.asarray(filled)[np.asarray(valid)], np.asarray(image)[np.asarray(valid)])
    # A hole inside a constant region takes that constant; a hole on the seam is filled from both sides.
    flat = jnp.full((16, 32, 3), 0.25).at[:, :16].set(0.75)
    out = warp.fill_holes(flat, valid)
    np.testing.assert_allclose(out[5:7, 10:13], 0.75, atol=1e-6)
    assert 0.25 <= float(out[0, 31, 0]) <= 0.75
    # Nothing valid: nothing to fill from, zeros.
    assert float(jnp.abs(warp.fill_holes(image, jnp.zeros((16, 32), bool))).max()) == 0.0


# ------------------------------------------------------------------ bad input (issue #20)


def test_integer_images_are_refused():
    image, depth = render(np.zeros(3), height=16, width=32)
    q = (image * 255).astype(jnp.uint8)  # would quantise the splat weights: a shrunken valid mask
    R, t = sphere.rotation_matrix(0.3), jnp.array([0.1, 0.0, 0.0])
    with pytest.raises(TypeError, match=r"synthesize_view: image must be floating point .*got dtype uint8"):
        warp.synthesize_view(q, depth, R, t)
    with pytest.raises(TypeError, match="uint8"):  # static: under jit too
        jax.jit(warp.synthesize_view)(q, depth, R, t)
    with pytest.raises(TypeError, match=r"backward_warp: image must be floating point .*got dtype int32"):
        warp.backward_warp(q.astype(jnp.int32), depth, R, t)
    valid = jnp.ones((16, 32), bool)
    with pytest.raises(TypeError, match=r"fill_holes: image must be floating point .*got dtype uint8"):
        warp.fill_holes(q, valid)
    with pytest.raises(TypeError, match=r"fill_holes: valid must be a boolean mask, got dtype float32"):
        warp.fill_holes(image, valid.astype(jnp.float32))


@pytest.mark.parametrize("bad, what", [(-1.0, "1 negative"), (np.nan, "1 NaN"), (np.inf, r"1 \+inf")])
def test_bad_ranges_are_refused_eagerly(bad, what):
    image, depth = render(np.zeros(3), height=16, width=32)
    R, t = sphere.rotation_matrix(0.3), jnp.array([0.1, 0.2, 0.0])
    broken = depth.at[0, 0].set(0.0).at[5, 7].set(bad)  # 0 is fine: it marks an invalid pixel
    with pytest.raises(ValueError, match=rf"synthesize_view: depth must be a range map .*>= 0.*got {what}.*\(5, 7\)"):
        warp.synthesize_view(image, broken, R, t)
    with pytest.raises(ValueError, match=rf"backward_warp: depth must be .*got {what}"):
        warp.backward_warp(image, broken, R, t)
    # Under jit nothing is checked (documented): no error. synthesize_view does not splat the
    # pixel (a NaN/inf one may also blank or NaN the pixels it lands on); backward_warp marks a
    # negative/NaN range invalid and gives NaN for +inf.
    _, _, clean_valid = jax.jit(warp.synthesize_view)(image, depth.at[0, 0].set(0.0), R, t)
    out_image, out_depth, valid = jax.jit(warp.synthesize_view)(image, broken, R, t)
    assert out_image.shape == image.shape and valid.shape == depth.shape
    leaked = np.isnan(np.asarray(out_image)).any() or np.isnan(np.asarray(out_depth)).any()
    assert leaked or int(valid.sum()) <= int(clean_valid.sum())
    warped, bw_valid = jax.jit(warp.backward_warp)(image, broken, R, t)
    if np.isinf(bad):
        assert np.isnan(np.asarray(warped[5, 7])).all()
    else:
        assert not bool(bw_valid[5, 7]) and float(jnp.abs(warped[5, 7]).max()) == 0.0


BAD_MAPS = [
    (np.full((3, 3), np.nan), "rotation must be finite"),
    (np.diag([1.0, np.inf, 1.0]), "rotation must be finite"),
    (np.zeros((3, 3)), "rotation must be an invertible linear map, got a singular matrix"),
    (np.array([[1.0, 0, 0], [0, 1, 0], [1, 1, 0]]), "rotation must be an invertible linear map"),  # rank 2
]


@pytest.mark.parametrize("rotation, message", BAD_MAPS)
def test_non_finite_or_singular_maps_are_refused_eagerly(rotation, message):
    image, depth = render(np.zeros(3), height=16, width=32)
    rotation = jnp.asarray(rotation, jnp.float32)
    t = jnp.zeros(3)
    with pytest.raises(ValueError, match="synthesize_view: " + message):
        warp.synthesize_view(image, depth, rotation, t)
    with pytest.raises(ValueError, match="backward_warp: " + message):
        warp.backward_warp(image, depth, rotation, t)
    with pytest.raises(ValueError, match="transform_points: " + message):
        warp.transform_points(jnp.ones((4, 3)), rotation, t)
    # Under jit the values are not checked (documented): no error; a NaN map poisons the result.
    _, _, valid = jax.jit(warp.synthesize_view)(image, depth, rotation, t)
    warped, _ = jax.jit(warp.backward_warp)(image, depth, rotation, t)
    moved = jax.jit(warp.transform_points)(jnp.ones((4, 3)), rotation, t)
    if np.isnan(np.asarray(rotation)).all():
        assert not bool(valid.any())  # documented: every pixel invalid
        assert np.isnan(np.asarray(warped)).any() and np.isnan(np.asarray(moved)).all()


def test_pose_translation_and_points_are_checked():
    image, depth = render(np.zeros(3), height=16, width=32)
    R = sphere.rotation_matrix(0.2)
    with pytest.raises(ValueError, match=r"synthesize_view: translation must be finite"):
        warp.synthesize_view(image, depth, R, jnp.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"backward_warp: translation must be finite"):
        warp.backward_warp(image, depth, R, jnp.array([np.inf, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"transform_points: translation must be \(3,\), got shape \(4, 3\)"):
        warp.transform_points(jnp.ones((4, 3)), R, jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"transform_points: rotation must be \(3, 3\), got shape \(3,\)"):
        warp.transform_points(jnp.ones((4, 3)), jnp.ones(3), jnp.zeros(3))
    with pytest.raises(ValueError, match=r"transform_points: points must be \(\.\.\., 3\).*got shape \(4, 2\)"):
        warp.transform_points(jnp.ones((4, 2)), R, jnp.zeros(3))
    with pytest.raises(ValueError, match=r"backward_warp: rotation must be \(3, 3\)"):  # static: under jit too
        jax.jit(warp.backward_warp)(image, depth, jnp.eye(4), jnp.zeros(3))


def test_non_rigid_invertible_maps_are_accepted():
    # The view transform is any invertible map: a stretch diag(k, k, 1) (the losses' stretch
    # views) and a reflection are not rotations, and stay allowed.
    image, depth = render(np.zeros(3), height=16, width=32)
    points = sphere.depth_to_points(depth)
    for m in (stretch_matrix(1.3), stretch_matrix(0.64), jnp.diag(jnp.array([1.0, -1.0, 1.0]))):
        np.testing.assert_array_equal(warp.transform_points(points, m, jnp.zeros(3)), points @ m)
        _, _, valid = warp.synthesize_view(image, depth, m, jnp.zeros(3))
        assert bool(valid.any())
        warp.backward_warp(image, depth, m, jnp.zeros(3))


def stretch_matrix(k):
    return jnp.diag(jnp.array([k, k, 1.0], jnp.float32))
