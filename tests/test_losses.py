"""Training objectives against analytic scenes and NumPy re-computations.

Truths: box rooms and a floor plane ray-cast in NumPy (tests/analytic.py), NumPy mirrors
of a tiny toy network, and NumPy versions of the flips, rolls and RMSEs the losses are
built from. Shapes are tiny (16x32, 32x64) so the file stays fast on a shared 2-core CPU.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import analytic
from pcal_jax import losses, sphere, stretch, warp

H, W = 32, 64
LO, HI = np.array([-2.5, -2.0, -1.4]), np.array([3.0, 2.5, 1.3])


# ------------------------------------------------------------------ toy network (+ NumPy twin)

PARAMS = {
    "w": jnp.array([0.8, -0.5, 0.3]),
    "b": jnp.array(0.1),
    "c": jnp.array(0.7),  # weight of the left neighbour's red: breaks mirror equivariance
    "g": jnp.array(0.4),  # a longitude-dependent bias: breaks mirror and yaw equivariance
    "f": jnp.array([[0.5, -0.2], [0.1, 0.4], [-0.3, 0.2]]),
}


def toy_net(params, image):
    """(H, W, 3) -> (depth (H, W) in (1, ∞), features (H, W, 2))."""
    u = sphere.pixel_lonlat(*image.shape[:2])[0]
    x = image @ params["w"] + params["b"] + params["c"] * jnp.roll(image[..., 0], 1, axis=1)
    x = x + params["g"] * jnp.sin(u + 0.3)
    return 1.0 + 2.0 * jax.nn.softplus(x), jnp.tanh(image @ params["f"])


def np_toy_depth(params, image):
    p = {k: np.asarray(v, np.float64) for k, v in params.items()}
    image = np.asarray(image, np.float64)
    width = image.shape[1]
    u = ((np.arange(width) + 0.5) / width - 0.5) * 2 * np.pi
    x = image @ p["w"] + p["b"] + p["c"] * np.roll(image[..., 0], 1, axis=1) + p["g"] * np.sin(u + 0.3)
    return 1.0 + 2.0 * np.log1p(np.exp(x))


def np_rmse(a, b, valid=None):
    valid = np.ones(np.shape(a), bool) if valid is None else valid
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[valid]
    return np.sqrt(np.mean(d**2)) if d.size else 0.0


def smooth_image(height=H, width=W, seed=0):
    r = np.asarray(sphere.pixel_rays(height, width), np.float64)
    m = np.random.default_rng(seed).normal(size=(3, 3))
    return jnp.asarray(0.5 + 0.4 * np.sin(r @ m.T), jnp.float32)


def room(camera=np.zeros(3), rotation=None, scale=1.0, height=H, width=W, vertical=1.0):
    """(image, depth) of the box room scaled horizontally by ``scale`` (vertically by
    ``vertical``), seen from ``camera``."""
    s = np.array([scale, scale, vertical])
    lo, hi = LO * s, HI * s
    depth = analytic.render_box_room(height, width, camera, lo, hi, rotation=rotation)
    r = analytic.rays(height, width)
    if rotation is not None:
        r = r @ np.asarray(rotation).T
    image = analytic.wall_colour(camera + r * depth[..., None], lo, hi)
    return jnp.asarray(image, jnp.float32), jnp.asarray(depth)


# ------------------------------------------------------------------------------ masked RMSE


def test_masked_rmse_matches_numpy_and_has_nan_free_gradients():
    rng = np.random.default_rng(0)
    pred, target = rng.uniform(1, 3, (2, 8, 9)).astype(np.float32)
    valid = rng.random((8, 9)) > 0.4
    target_inf = np.where(valid, target, np.inf).astype(np.float32)  # garbage outside the mask
    f = jax.jit(jax.value_and_grad(losses.masked_rmse))
    value, grad = f(jnp.asarray(pred), jnp.asarray(target_inf), jnp.asarray(valid))
    np.testing.assert_allclose(value, np_rmse(pred, target, valid), rtol=1e-6)
    assert np.isfinite(np.asarray(grad)).all() and (np.asarray(grad)[~valid] == 0).all()
    value, grad = f(jnp.asarray(target), jnp.asarray(target), jnp.asarray(valid))  # pred == target
    assert float(value) == 0.0 and np.isfinite(np.asarray(grad)).all()
    value, grad = f(jnp.asarray(pred), jnp.asarray(target), jnp.zeros((8, 9), bool))  # nothing valid
    assert float(value) == 0.0 and np.isfinite(np.asarray(grad)).all()
    with pytest.raises(TypeError, match="boolean"):
        losses.masked_rmse(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(valid, jnp.float32))


# ---------------------------------------------------------------------- Chamfer / normal


def options(**kwargs):
    return losses.ChamferNormalOptions(**kwargs)


@pytest.fixture(scope="module")
def geometry():
    # The options are a frozen (hashable) dataclass: a static argument of the jitted loss.
    return jax.jit(losses.chamfer_normal_loss, static_argnames="options")


@pytest.fixture(scope="module")
def moved_room():
    t = np.array([0.3, -0.25, 0.1])
    R = np.asarray(sphere.rotation_matrix(0.7))
    _, depth = room()
    _, view_depth = room(camera=t, rotation=R)  # the exact view: rendered at the new pose
    return depth, view_depth, jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)


def test_chamfer_normal_options_defaults_and_validation():
    # The official values (15 neighbours, the 0.5 m² outlier cut) and the paper's M = 4096.
    assert losses.ChamferNormalOptions() == options(num_points=4096, num_neighbors=15, max_sq_dist=0.5, chunk=1024,
                                                    scale_invariant=False)
    a, b = options(num_points=256), options(num_points=256)
    assert a == b and hash(a) == hash(b) and a != options(num_points=512)  # usable as a static argument
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.num_points = 512
    for name, bad in (("num_points", 0), ("num_points", -3), ("num_neighbors", True), ("num_neighbors", 2.0),
                      ("chunk", 0), ("chunk", "64")):
        with pytest.raises(ValueError, match=rf"ChamferNormalOptions\.{name} must be a positive integer"):
            options(**{name: bad})
    for bad in (0.0, -0.5, float("nan"), "0.5", False):
        with pytest.raises(ValueError, match=r"ChamferNormalOptions\.max_sq_dist must be a positive number"):
            options(max_sq_dist=bad)
    assert options(max_sq_dist=1).max_sq_dist == 1  # an int is a number
    for bad in ("no", 1, None):
        with pytest.raises(TypeError, match="scale_invariant must be True or False"):
            options(scale_invariant=bad)


def test_geometry_losses_vanish_for_the_true_depth_and_grow_with_scale_error(geometry, moved_room):
    depth, view_depth, R, t = moved_room
    valid = jnp.ones((H, W), bool)
    key = jax.random.PRNGKey(0)
    values = {s: geometry(key, depth * s, view_depth, valid, R, t, options=options(num_points=1024))
              for s in (0.8, 1.0, 1.1, 1.25)}
    assert all(isinstance(v, losses.ChamferNormal) and v.chamfer.shape == v.normal.shape == () for v in values.values())
    chamfer = {s: float(v.chamfer) for s, v in values.items()}
    normal = {s: float(v.normal) for s, v in values.items()}
    # True depth: only the sampling gap between two sets of M points on the same walls
    # (≈ (pixel spacing)² / 4 at 32x64) and wall corners for the normals.
    assert chamfer[1.0] < 0.03 and normal[1.0] < 0.07, (chamfer, normal)
    assert chamfer[1.0] < chamfer[1.1] < chamfer[1.25], chamfer
    assert normal[1.0] < normal[1.1] < normal[1.25], normal
    assert chamfer[0.8] > 3 * chamfer[1.0] and normal[0.8] > 3 * normal[1.0]


def np_chamfer_normal(depth, view_depth, view_valid, R, t, valid, k, max_sq_dist):
    """Both terms in float64 NumPy with brute-force neighbours, every valid pixel of D̂ a query
    (what the loss draws when num_points >= H·W): PCA normals of D̂'s k nearest points, moved
    by R⁻¹ n; Chamfer over the x whose nearest view point is closer than the cut; the normal
    term over those x and their k nearest view points."""
    rays = analytic.rays(*depth.shape)
    depth, view_depth = np.asarray(depth, np.float64), np.asarray(view_depth, np.float64)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    ok = np.asarray(valid) & (depth > 0)
    p = (rays * depth[..., None])[ok]
    nb = np.argsort(((p[:, None] - p[None]) ** 2).sum(-1), axis=1, kind="stable")[:, :k]
    centred = p[nb] - p[nb].mean(axis=1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))[1][:, :, 0]
    normals = np.where((normals * p).sum(-1, keepdims=True) > 0, -normals, normals)  # toward the camera
    x = (p - t) @ R  # Rᵀ (p − t), row-wise
    y = (rays * view_depth[..., None])[np.asarray(view_valid) & (view_depth > 0)]
    d = ((x[:, None] - y[None]) ** 2).sum(-1)
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    nearest = d[np.arange(len(x)), order[:, 0]]
    used = nearest < max_sq_dist
    moved = normals @ np.linalg.inv(R).T
    moved /= np.linalg.norm(moved, axis=-1, keepdims=True)
    plane = np.abs(np.einsum("mi,mki->mk", moved, y[order] - x[:, None]))
    return nearest[used].mean(), plane[used].mean(), used.mean()


@pytest.mark.parametrize("max_sq_dist", [0.5, 0.03])  # 0.03 m²: the cut removes about half the pairs
def test_chamfer_normal_loss_is_the_numpy_brute_force_when_every_pixel_is_drawn(geometry, moved_room, max_sq_dist):
    depth, view_depth, R, t = moved_room
    rng = np.random.default_rng(6)
    valid = rng.random((H, W)) > 0.15
    view_valid = rng.random((H, W)) > 0.1
    pred = depth * 1.1
    k = 8
    # num_points above H·W: min(M, H·W) points are drawn without replacement, i.e. every valid pixel.
    got = geometry(jax.random.PRNGKey(3), pred, view_depth, jnp.asarray(view_valid), R, t, valid=jnp.asarray(valid),
                   options=options(num_points=H * W + 100, num_neighbors=k, max_sq_dist=max_sq_dist))
    cham, normal, share = np_chamfer_normal(pred, view_depth, view_valid, R, t, valid, k, max_sq_dist)
    assert (share == 1.0) if max_sq_dist == 0.5 else (0.2 < share < 0.9), share
    np.testing.assert_allclose(float(got.chamfer), cham, rtol=1e-5)
    np.testing.assert_allclose(float(got.normal), normal, rtol=2e-4)  # float32 PCA vs float64 eigh
    # The Chamfer term is the nearest of the k neighbours: independent of k.
    fewer = geometry(jax.random.PRNGKey(3), pred, view_depth, jnp.asarray(view_valid), R, t, valid=jnp.asarray(valid),
                     options=options(num_points=H * W + 100, num_neighbors=3, max_sq_dist=max_sq_dist))
    np.testing.assert_allclose(float(fewer.chamfer), float(got.chamfer), rtol=1e-6)


def test_the_key_drives_the_subsampling_and_the_chamfer_term_ignores_k(geometry, moved_room):
    depth, view_depth, R, t = moved_room
    valid = jnp.ones((H, W), bool)
    key = jax.random.PRNGKey(3)
    both = geometry(key, depth * 1.1, view_depth, valid, R, t, options=options(num_points=512, num_neighbors=8))
    # Chamfer alone is ``.chamfer`` whatever k: the nearest neighbour is the first of the k.
    alone = geometry(key, depth * 1.1, view_depth, valid, R, t, options=options(num_points=512, num_neighbors=3))
    np.testing.assert_allclose(float(alone.chamfer), float(both.chamfer), rtol=1e-6)
    assert float(alone.normal) != float(both.normal)
    other = geometry(jax.random.PRNGKey(4), depth * 1.1, view_depth, valid, R, t,
                     options=options(num_points=512, num_neighbors=8))
    assert float(other.chamfer) != float(both.chamfer)  # the key drives the subsampling


def _np_mean_sq_range(depth, valid):
    lat = (0.5 - (np.arange(depth.shape[0]) + 0.5) / depth.shape[0]) * np.pi  # row centres
    w = np.cos(lat)[:, None] * valid
    return float((w * depth**2).sum() / w.sum())


def test_scale_invariant_geometry_divides_by_the_mean_squared_range(geometry, moved_room):
    depth, view_depth, R, t = moved_room
    valid = jnp.ones((H, W), bool)
    key = jax.random.PRNGKey(5)
    plain = geometry(key, depth * 1.1, view_depth, valid, R, t, options=options(num_points=512))
    normed = geometry(key, depth * 1.1, view_depth, valid, R, t, options=options(num_points=512, scale_invariant=True))
    r2 = 0.5 * (_np_mean_sq_range(np.asarray(depth) * 1.1, np.ones((H, W))) +
                _np_mean_sq_range(np.asarray(view_depth), np.ones((H, W))))
    np.testing.assert_allclose(float(normed.chamfer), float(plain.chamfer) / r2, rtol=1e-5)
    np.testing.assert_allclose(float(normed.normal), float(plain.normal) / np.sqrt(r2), rtol=1e-5)


def test_scale_invariant_geometry_does_not_reward_shrinking_noisy_predictions(moved_room):
    # Two noisy predictions of the same room seen from a pure rotation (t = 0): scaling both
    # by s scales every distance by s. The metric losses then fall as s², the normalised ones
    # do not change — so their derivative in s is zero where the metric one is positive.
    depth, view_depth, R, _ = moved_room
    rng = np.random.default_rng(0)
    _, rotated = room(rotation=np.asarray(R))
    noisy = jnp.asarray(np.asarray(depth) * (1 + 0.05 * rng.standard_normal((H, W))), jnp.float32)
    noisy_view = jnp.asarray(np.asarray(rotated) * (1 + 0.05 * rng.standard_normal((H, W))), jnp.float32)
    valid = jnp.ones((H, W), bool)
    zero = jnp.zeros(3)
    key = jax.random.PRNGKey(1)

    def total(s, scale_invariant):
        c, n = losses.chamfer_normal_loss(key, s * noisy, s * noisy_view, valid, R, zero,
                                          options=options(num_points=512, scale_invariant=scale_invariant))
        return c + n

    # One program per form (s is traced): the value at s = 0.7 reuses the one that gave s = 1.
    value_and_slope = jax.jit(jax.value_and_grad(total), static_argnums=1)
    _, d_plain = value_and_slope(1.0, False)
    normed_at_1, d_normed = value_and_slope(1.0, True)
    assert float(d_plain) > 0.01, float(d_plain)
    assert abs(float(d_normed)) < 1e-3 * float(d_plain), (float(d_normed), float(d_plain))
    np.testing.assert_allclose(float(value_and_slope(0.7, True)[0]), float(normed_at_1), rtol=1e-4)


def test_n_views_at_once_are_each_view_alone(moved_room):
    # One draw of D̂'s points shared by the views: with dense references the single-view
    # loss under the same key draws the same points, so each view's value must agree.
    depth, view_depth, R, t = moved_room
    k = 1.2
    _, stretched = room(scale=k)
    view_depths = jnp.stack([view_depth, stretched, depth])
    valids = jnp.ones((3, H, W), bool)
    rotations = jnp.stack([R, stretch.stretch_transform(k), jnp.eye(3)])
    translations = jnp.stack([t, jnp.zeros(3), jnp.zeros(3)])
    key = jax.random.PRNGKey(4)
    opts = options(num_points=256, num_neighbors=8, scale_invariant=True)
    many = jax.jit(lambda *a: losses.chamfer_normal_loss(key, *a, options=opts))(
        depth, view_depths, valids, rotations, translations)
    one = lambda vd, vv, r, tt: losses.chamfer_normal_loss(key, depth, vd, vv, r, tt, options=opts)
    single = jax.jit(jax.vmap(one))(view_depths, valids, rotations, translations)
    assert isinstance(many, losses.ChamferNormal) and many.chamfer.shape == many.normal.shape == (3,)
    np.testing.assert_allclose(np.asarray(many.chamfer), np.asarray(single.chamfer), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(many.normal), np.asarray(single.normal), rtol=1e-5, atol=1e-7)
    assert float(many.chamfer[2]) < float(many.chamfer[0])  # the identity view of D̂ itself: only the sampling gap
    with pytest.raises(ValueError, match="views disagree"):
        losses.chamfer_normal_loss(key, depth, view_depths, valids, rotations[:2], translations, options=opts)
    with pytest.raises(ValueError, match="views disagree"):
        losses.chamfer_normal_loss(key, depth, view_depths, valids, rotations, translations[0], options=opts)
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        losses.chamfer_normal_loss(key, depth, view_depths[None], valids[None], rotations, translations, options=opts)


def test_normals_moved_into_the_view_are_the_normals_of_the_moved_cloud(moved_room):
    # Independent truth: PCA normals estimated afresh on the moved (rigid) or stretched cloud.
    from pcal_jax import pointcloud
    from pcal_jax.losses import chamfer

    depth, _, R, t = moved_room
    points = sphere.depth_to_points(depth).reshape(-1, 3)
    normals = pointcloud.estimate_normals(points, 15)
    for rotation, translation, floor in ((R, t, 0.9999), (stretch.stretch_transform(1.3), jnp.zeros(3), 0.99)):
        moved = warp.transform_points(points, rotation, translation)
        fresh = np.asarray(pointcloud.estimate_normals(moved, 15))
        carried = np.asarray(chamfer._transform_normals(normals, rotation))
        cos = np.abs(np.sum(fresh * carried, axis=-1))  # the sign is the camera's side: ignored
        np.testing.assert_allclose(np.linalg.norm(carried, axis=-1), 1.0, rtol=1e-5)
        # Rigid: every normal. Stretch: planar neighbourhoods (most of a box room's pixels).
        assert np.median(cos) > floor and np.mean(cos > 0.99) > 0.8, (np.median(cos), np.mean(cos > 0.99))
    wrong = np.asarray(pointcloud.estimate_normals(warp.transform_points(points, R, t), 15))
    walls = np.abs(np.asarray(normals)[:, 2]) < 0.5  # the yaw turns wall normals only
    assert np.median(np.abs(np.sum(wrong * np.asarray(normals), axis=-1))[walls]) < 0.9  # unrotated ones differ


def test_a_stretch_is_a_valid_view_transform(geometry):
    # A stretched panorama as the "synthetic view": R = diag(k, k, 1), t = 0, and the view
    # is the room scaled horizontally by k (rendered, not warped).
    k = 1.25
    _, depth = room()
    _, stretched = room(scale=k)
    valid = jnp.ones((H, W), bool)
    key = jax.random.PRNGKey(1)
    opts = options(num_points=1024)
    true = geometry(key, depth, stretched, valid, stretch.stretch_transform(k), jnp.zeros(3), options=opts)
    wrong = geometry(key, depth, stretched, valid, jnp.eye(3), jnp.zeros(3), options=opts)
    assert float(true.chamfer) < 0.03 and float(true.normal) < 0.07, true
    assert float(wrong.chamfer) > 3 * float(true.chamfer), (true, wrong)
    assert float(wrong.normal) > 2 * float(true.normal), (true, wrong)


def test_normal_loss_on_a_floor_is_the_height_error(geometry):
    # Scene: an infinite floor 1.2 m below the camera (ranges beyond 6 m cut). With D̂ = s·D
    # every moved point lies on the plane z = −1.2 s and every view point on z = −1.2 − t_z,
    # so each point-to-plane distance is |s − 1| · 1.2 exactly (normals vertical).
    h, tz = 1.2, 0.1
    rays = analytic.rays(H, W)
    t = np.array([0.3, -0.2, tz])
    R = np.asarray(sphere.rotation_matrix(1.0))

    def floor(origin_z, rotation=None):
        r = rays if rotation is None else rays @ rotation.T
        with np.errstate(divide="ignore"):
            d = np.where(r[..., 2] < -1e-3, (-h - origin_z) / r[..., 2], 0.0)
        return jnp.asarray(np.where(d < 6.0, d, 0.0), jnp.float32)

    depth, view_depth = floor(0.0), floor(tz, R)
    key = jax.random.PRNGKey(2)
    view_valid = view_depth > 0
    args = (view_depth, view_valid, jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32))
    opts = options(num_points=512)
    cham_true, normal_true = geometry(key, depth, *args, options=opts)
    assert float(normal_true) < 1e-4 and float(cham_true) < 0.05
    s = 1.2
    cham, normal = geometry(key, depth * s, *args, options=opts)
    np.testing.assert_allclose(normal, (s - 1) * h, rtol=1e-3)
    assert float(cham) >= ((s - 1) * h) ** 2 * (1 - 1e-4)
    # A height error of 0.84 m puts every pair beyond 0.5 m²: all ignored, both losses 0.
    cham, normal = geometry(key, depth * 1.7, *args, options=opts)
    assert float(cham) == 0.0 and float(normal) == 0.0
    # ... and a cut above 0.84² = 0.71 m² keeps them: the normal term is the height error again.
    cham, normal = geometry(key, depth * 1.7, *args, options=options(num_points=512, max_sq_dist=0.8))
    np.testing.assert_allclose(normal, 0.7 * h, rtol=1e-3)


def test_geometry_losses_with_nothing_valid_are_zero_with_finite_gradients(moved_room):
    depth, view_depth, R, t = moved_room
    f = jax.jit(jax.value_and_grad(lambda d, vd: sum(losses.chamfer_normal_loss(
        jax.random.PRNGKey(0), d, vd, jnp.zeros((H, W), bool), R, t, options=options(num_points=256))),
        argnums=(0, 1)))
    value, grads = f(depth, view_depth)
    assert float(value) == 0.0 and all(np.isfinite(np.asarray(g)).all() for g in grads)


def test_geometry_losses_reject_bad_input(moved_room):
    depth, view_depth, R, t = moved_room
    key, valid = jax.random.PRNGKey(0), jnp.ones((H, W), bool)
    with pytest.raises(ValueError, match="view_depth"):
        losses.chamfer_normal_loss(key, depth, view_depth[:-1], valid[:-1], R, t)
    with pytest.raises(TypeError, match="view_valid"):
        losses.chamfer_normal_loss(key, depth, view_depth, valid.astype(jnp.float32), R, t)
    with pytest.raises(ValueError, match="view_valid"):
        losses.chamfer_normal_loss(key, depth, view_depth, valid[:-1], R, t)
    with pytest.raises(ValueError, match="rotation"):
        losses.chamfer_normal_loss(key, depth, view_depth, valid, jnp.eye(4), t)
    with pytest.raises(ValueError, match="translation"):
        losses.chamfer_normal_loss(key, depth, view_depth, valid, R, t[:2])
    with pytest.raises(ValueError, match="depth"):
        losses.chamfer_normal_loss(key, depth[None], view_depth, valid, R, t)
    with pytest.raises(TypeError, match="valid"):
        losses.chamfer_normal_loss(key, depth, view_depth, valid, R, t, valid=depth)


# ------------------------------------------------------------------------------- stretch


@pytest.fixture(scope="module")
def targets_fn():
    # SceneSizeRule is a frozen dataclass: static; a precomputed SceneSize is a pytree of arrays.
    return jax.jit(losses.stretch_targets, static_argnums=2, static_argnames="rule")


def reference_room(image):
    """A "network" that always predicts the reference room, whatever the image."""
    return room()[1] + 0.0 * image[..., 0]


@pytest.mark.parametrize("scene_scale,ks", [(2.0, (0.8, 0.64)), (0.4, (1.25, 1.5625))])
def test_stretch_targets_are_the_analytic_stretch_of_the_reference_depth(targets_fn, scene_scale, ks):
    # With a reference network that always sees the reference room, the target for k is the
    # reference room scaled horizontally by 1/k: a large scene (mean depth > 2.5) uses
    # k ∈ {σ, σ²}, a small one (< 1) k ∈ {1/σ, 1/σ²}.
    image, depth = room(scale=scene_scale, vertical=min(scene_scale, 1.0))
    assert (float(depth.mean()) > 2.5) if scene_scale > 1 else (float(depth.mean()) < 1.0)
    targets, valid, active = targets_fn(depth, image, reference_room)
    assert float(active) == 1.0 and bool(valid.all())
    for target, k in zip(np.asarray(targets), ks):
        expected = np.asarray(room(scale=1.0 / k)[1])
        rel = np.abs(target - expected) / expected
        assert np.median(rel) < 2e-3 and np.percentile(rel, 95) < 0.03, (k, np.median(rel))
    loss = jax.jit(losses.stretch_loss, static_argnums=2)(depth, image, reference_room)
    want = np.mean([np_rmse(depth, room(scale=1.0 / k)[1]) for k in ks])
    np.testing.assert_allclose(loss, want, rtol=0.02)


def test_stretch_loss_is_zero_inside_the_thresholds(targets_fn):
    image = smooth_image()
    depth = jnp.full((H, W), 1.8) + 0.3 * image[..., 0]  # mean inside [1, 2.5]
    targets, valid, active = targets_fn(depth, image, reference_room)
    assert float(active) == 0.0 and not bool(valid.any())
    value, grad = jax.jit(jax.value_and_grad(losses.stretch_loss), static_argnums=2)(depth, image, reference_room)
    assert float(value) == 0.0 and float(jnp.abs(grad).max()) == 0.0


@pytest.mark.parametrize("sigma", [0.8, 0.7])
def test_stretch_targets_compose_stretch_reference_unstretch(targets_fn, sigma):
    # An image-dependent reference network: the target is S^{1/k}(F_ref(S^k(I))), in that order,
    # with k ∈ {σ, σ²} for this large scene (σ from the rule).
    image = smooth_image()
    depth = jnp.full((H, W), 3.0)
    ref = lambda im: 1.0 + im[..., 0] * im[..., 1]
    targets, _, _ = targets_fn(depth, image, ref, rule=stretch.SceneSizeRule(sigma=sigma))
    for target, k in zip(targets, (sigma, sigma**2)):
        expected = stretch.stretch_depth(ref(stretch.stretch_image(image, k)), 1.0 / k)
        np.testing.assert_allclose(target, expected, rtol=1e-5)


def test_stretch_log_thresholds_and_per_sample_selection(targets_fn):
    image = smooth_image()
    # mean 1.05: inside [1, 2.5] but mean log = 0.049 < 0.1 -> active only with log thresholds.
    depth = jnp.full((H, W), 1.05)
    log_rule = stretch.SceneSizeRule(low=0.1, high=0.9, log_depth=True)
    assert float(targets_fn(depth, image, reference_room)[2]) == 0.0
    assert float(targets_fn(depth, image, reference_room, rule=log_rule)[2]) == 1.0
    # vmapped: each sample selects its own ks in-graph.
    depths = jnp.stack([jnp.full((H, W), 0.5), jnp.full((H, W), 1.5), jnp.full((H, W), 4.0)])
    images = jnp.stack([image] * 3)
    batched = jax.jit(jax.vmap(lambda d, im: losses.stretch_targets(d, im, reference_room)))
    targets, valid, active = batched(depths, images)
    np.testing.assert_array_equal(active, [1.0, 0.0, 1.0])
    for i in (0, 2):
        np.testing.assert_allclose(targets[i], targets_fn(depths[i], image, reference_room)[0], rtol=1e-5)


def _size(depth, rule):
    small, large = jax.jit(stretch.scene_size, static_argnums=1)(jnp.asarray(depth, jnp.float32), rule)
    return bool(small), bool(large)


def test_scene_size_by_hand():
    plain = stretch.SceneSizeRule()  # mean range: small below 1 m, large above 2.5 m
    log = stretch.SceneSizeRule(low=0.1, high=0.9, log_depth=True)  # mean log range
    full = lambda v: np.full((H, W), v)
    # Constant maps: mean range = the value, mean log range = its log.
    assert _size(full(0.5), plain) == (True, False)
    assert _size(full(3.0), plain) == (False, True)
    assert _size(full(2.0), plain) == (False, False)
    assert _size(full(1.0), plain) == (False, False) and _size(full(2.5), plain) == (False, False)  # strict
    assert _size(full(1.0), log) == (True, False)  # log 1 = 0 < 0.1 (while 1 m is not < 1 m above)
    assert _size(full(3.0), log) == (False, True)  # log 3 = 1.10 > 0.9
    assert _size(full(2.0), log) == (False, False)  # log 2 = 0.69
    # Half 0.25 m, half 3.5 m: mean range 1.875 (neither); mean log (−1.386 + 1.253) / 2 = −0.07
    # (small) — the mean of the logs, not the log of the mean (0.63, neither).
    halves = np.where(np.arange(W) < W // 2, 0.25, 3.5)[None].repeat(H, 0)
    assert _size(halves, plain) == (False, False) and _size(halves, log) == (True, False)
    # Invalid (zero) pixels are ignored: 1.8 m on valid pixels is neither (with the zeros the
    # mean would be 0.9: small); 3 m stays large in log (a zero would give log 0 = −inf).
    holes = np.arange(H * W).reshape(H, W) % 2 == 0
    assert _size(np.where(holes, 0.0, 1.8), plain) == (False, False)
    assert _size(np.where(holes, 0.0, 3.0), plain) == (False, True)
    assert _size(np.where(holes, 0.0, 3.0), log) == (False, True)
    # Per sample under vmap.
    maps = jnp.asarray(np.stack([full(0.5), full(2.0), full(3.0)]), jnp.float32)
    small, large = jax.vmap(lambda d: stretch.scene_size(d, plain))(maps)
    np.testing.assert_array_equal(small, [True, False, False])
    np.testing.assert_array_equal(large, [False, False, True])
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        stretch.scene_size(jnp.ones((2, H, W)), plain)


def test_stretch_targets_take_a_precomputed_scene_size(targets_fn):
    image = smooth_image()
    ref = lambda im: 1.0 + im[..., 0] * im[..., 1]
    rule = stretch.SceneSizeRule()
    for depth in (jnp.full((H, W), 3.0), jnp.full((H, W), 0.6), jnp.full((H, W), 1.8)):
        default = targets_fn(depth, image, ref)
        given = targets_fn(depth, image, ref, size=stretch.scene_size(depth, rule))
        for a, b in zip(default, given):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The size given is the one used (not recomputed): a mid-sized scene told it is large gets
    # the large-scene targets k ∈ {σ, σ²}.
    depth = jnp.full((H, W), 1.8)
    forced = stretch.SceneSize(jnp.bool_(False), jnp.bool_(True))
    targets, valid, active = targets_fn(depth, image, ref, size=forced)
    assert float(active) == 1.0 and bool(valid.all())
    for target, k in zip(targets, (0.8, 0.64)):
        np.testing.assert_allclose(target, stretch.stretch_depth(ref(stretch.stretch_image(image, k)), 1.0 / k),
                                   rtol=1e-5)
    loss = jax.jit(losses.stretch_loss, static_argnums=2)(depth, image, ref, size=forced)
    np.testing.assert_allclose(float(loss), np.mean([np_rmse(depth, t) for t in np.asarray(targets)]), rtol=1e-5)
    assert float(jax.jit(losses.stretch_loss, static_argnums=2)(depth, image, ref)) == 0.0


def test_scene_size_rule_validation():
    rule = stretch.SceneSizeRule()
    assert (rule.low, rule.high, rule.sigma, rule.log_depth) == (1.0, 2.5, 0.8, False)
    assert hash(rule) == hash(stretch.SceneSizeRule()) and rule == stretch.SceneSizeRule()
    with pytest.raises(dataclasses.FrozenInstanceError):
        rule.sigma = 0.5
    for low, high in ((2.5, 2.5), (3.0, 1.0)):
        with pytest.raises(ValueError, match="low < high"):
            stretch.SceneSizeRule(low=low, high=high)
    for sigma in (0.0, 1.0, 1.25, -0.5):
        with pytest.raises(ValueError, match=r"sigma must lie in \(0, 1\)"):
            stretch.SceneSizeRule(sigma=sigma)
    for bad in (dict(low=float("nan")), dict(high=float("nan")), dict(sigma=float("nan"))):
        with pytest.raises(ValueError, match="must not be NaN"):
            stretch.SceneSizeRule(**bad)
    for bad in (dict(high="2.5"), dict(sigma=None), dict(low=True)):
        with pytest.raises(TypeError, match="must be a number"):
            stretch.SceneSizeRule(**bad)
    with pytest.raises(TypeError, match="log_depth must be True or False"):
        stretch.SceneSizeRule(log_depth="yes")
    assert stretch.SceneSizeRule(low=-1, high=0).low == -1  # log thresholds may be negative


# ------------------------------------------------------------------ consistency baselines


def predict(image):
    return toy_net(PARAMS, image)


def test_flip_loss():
    image = smooth_image()
    depth = predict(image)[0]
    got = jax.jit(losses.flip_loss, static_argnums=2)(depth, image, predict)
    mirrored = np_toy_depth(PARAMS, np.asarray(image)[:, ::-1])[:, ::-1]
    np.testing.assert_allclose(got, np_rmse(depth, mirrored), rtol=1e-4)
    assert float(got) > 1e-3
    # A per-pixel network is mirror-equivariant: exactly consistent.
    per_pixel = lambda im: toy_net({**PARAMS, "c": jnp.array(0.0), "g": jnp.array(0.0)}, im)
    consistent = jax.jit(lambda im: losses.flip_loss(per_pixel(im)[0], im, per_pixel))(image)
    assert float(consistent) < 1e-6


def test_drop_patches_drops_exactly_ten_percent():
    image = smooth_image()
    drop = jax.jit(losses.drop_patches)
    masks = []
    for seed in range(4):
        masked, keep = drop(jax.random.PRNGKey(seed), image)
        keep = np.asarray(keep)
        patches = keep.reshape(4, H // 4, 8, W // 8).transpose(0, 2, 1, 3).reshape(32, -1)
        assert (patches.all(axis=1) | ~patches.any(axis=1)).all()  # whole patches
        assert (~patches.any(axis=1)).sum() == 3  # round(0.1 * 32)
        np.testing.assert_array_equal(np.asarray(masked), np.asarray(image) * keep[..., None])
        masks.append(keep)
    assert len({m.tobytes() for m in masks}) > 1  # random per call


def test_mask_loss_value_and_stop_gradient():
    image = smooth_image()
    key = jax.random.PRNGKey(7)
    depth = predict(image)[0]
    masked, _ = losses.drop_patches(key, image)
    want = np_rmse(np_toy_depth(PARAMS, masked), depth)
    f = jax.jit(losses.mask_loss, static_argnums=3, static_argnames="stop_gradient_target")
    np.testing.assert_allclose(f(key, depth, image, predict), want, rtol=1e-4)

    @jax.jit
    def grads(depth):
        g = lambda stop: jax.grad(losses.mask_loss, argnums=1)(key, depth, image, predict, stop_gradient_target=stop)
        return g(True), g(False)

    stopped, through = grads(depth)
    assert float(jnp.abs(stopped).max()) == 0.0 and float(jnp.abs(through).max()) > 0.0


def test_photometric_loss_is_small_for_the_true_view_depth():
    t = np.array([0.3, -0.2, 0.1])
    R = np.asarray(sphere.rotation_matrix(-0.5))
    image, _ = room()
    view_image, view_depth = room(camera=t, rotation=R)
    valid = jnp.ones((H, W), bool)
    f = jax.jit(losses.photometric_loss)
    args = (image, view_image, valid, jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32))
    true, wrong = f(view_depth, *args), f(view_depth * 1.3, *args)
    assert float(true) < 0.02 and float(wrong) > 3 * float(true), (true, wrong)
    # Identity pose and the view equal to the image: the warp samples pixel centres exactly.
    same = f(view_depth, image, image, valid, jnp.eye(3), jnp.zeros(3))
    assert float(same) < 1e-5


def test_pseudo_label_loss():
    image = smooth_image()
    depth = predict(image)[0]
    got = jax.jit(losses.pseudo_label_loss, static_argnums=2)(depth, image, predict)
    # Yaw by 2πj/4 at W = 64 is a shift by 16j columns: rotated[x] = image[x + 16j].
    img = np.asarray(image)
    preds = [np.roll(np_toy_depth(PARAMS, np.roll(img, -16 * j, axis=1)), 16 * j, axis=1) for j in range(4)]
    np.testing.assert_allclose(got, np_rmse(depth, np.mean(preds, axis=0)), rtol=1e-3)
    assert float(got) > 1e-3
    # A network that commutes with column shifts (a circular convnet) is yaw-equivariant.
    shift_equivariant = lambda im: toy_net({**PARAMS, "g": jnp.array(0.0)}, im)
    consistent = jax.jit(lambda im: losses.pseudo_label_loss(shift_equivariant(im)[0], im, shift_equivariant))(image)
    assert float(consistent) < 1e-4


# ---------------------------------------------------------------------------- UDA baselines


def simple_style(content, style_image):
    """A stand-in F_style with a NumPy twin: move halfway to the style's mean colour."""
    return 0.5 * (content + jnp.mean(style_image, axis=(0, 1)))


def np_simple_style(content, style_image):
    return 0.5 * (np.asarray(content, np.float64) + np.asarray(style_image, np.float64).mean((0, 1)))


@pytest.fixture(scope="module")
def uda_data():
    image = smooth_image(seed=1)
    source_image, source_depth = room()
    source_depth = source_depth.at[:3].set(0.0)  # unlabelled rows
    return image, source_image, source_depth


def np_supervised(image, source_image, source_depth):
    """‖F(F_style(I_s; I_t)) − D_s‖₂ in NumPy, with the stand-in F_style."""
    pred = np_toy_depth(PARAMS, np_simple_style(source_image, image))
    return np_rmse(pred, source_depth, np.asarray(source_depth) > 0)


def np_smoothness(depth, image):
    d = np.asarray(depth, np.float64) / np.asarray(depth, np.float64).mean()
    im = np.asarray(image, np.float64)
    sx = np.abs(d - np.roll(d, -1, 1)) * np.exp(-np.abs(im - np.roll(im, -1, 1)).mean(-1))
    sy = np.abs(d[1:] - d[:-1]) * np.exp(-np.abs(im[1:] - im[:-1]).mean(-1))
    return sx.mean() + sy.mean()


def test_t2net_loss(uda_data):
    image, source_image, source_depth = uda_data
    depth = predict(image)[0]
    f = jax.jit(losses.t2net_loss, static_argnums=4, static_argnames=("style_fn", "smooth_weight"))
    got = f(depth, image, source_image, source_depth, predict, style_fn=simple_style, smooth_weight=0.5)
    sup = np_supervised(image, source_image, source_depth)
    np.testing.assert_allclose(got, sup + 0.5 * np_smoothness(depth, image), rtol=1e-4)
    assert np.isfinite(float(f(depth, image, source_image, source_depth, predict)))  # default AdaIN


def test_crdoco_loss(uda_data):
    image, source_image, source_depth = uda_data
    depth = predict(image)[0]
    f = jax.jit(losses.crdoco_loss, static_argnums=4, static_argnames=("style_fn", "consistency_weight"))
    got = f(depth, image, source_image, source_depth, predict, style_fn=simple_style, consistency_weight=2.0)
    sup = np_supervised(image, source_image, source_depth)
    cons = np_rmse(depth, np_toy_depth(PARAMS, np_simple_style(image, source_image)))
    np.testing.assert_allclose(got, sup + 2.0 * cons, rtol=1e-4)


def test_feature_consistency_loss(uda_data):
    image, source_image, source_depth = uda_data
    depth, features = predict(image)
    f = jax.jit(losses.feature_consistency_loss, static_argnums=4, static_argnames=("style_fn", "consistency_weight"))
    got = f(features, image, source_image, source_depth, predict, style_fn=simple_style, consistency_weight=3.0)
    sup = np_supervised(image, source_image, source_depth)
    translated = np_simple_style(image, source_image)
    feats = np.tanh(translated @ np.asarray(PARAMS["f"], np.float64))
    np.testing.assert_allclose(got, sup + 3.0 * np.mean((np.asarray(features) - feats) ** 2), rtol=1e-4)
    with pytest.raises(TypeError, match="features"):
        losses.feature_consistency_loss(features, image, source_image, source_depth, lambda im: predict(im)[0])


def test_gt_loss():
    rng = np.random.default_rng(4)
    depth = rng.uniform(1, 4, (H, W)).astype(np.float32)
    gt = np.where(rng.random((H, W)) > 0.2, rng.uniform(1, 4, (H, W)), 0.0).astype(np.float32)
    got = jax.jit(losses.gt_loss)(jnp.asarray(depth), jnp.asarray(gt))
    np.testing.assert_allclose(got, np_rmse(depth, gt, gt > 0), rtol=1e-5)
    with pytest.raises(ValueError, match="gt_depth"):
        losses.gt_loss(jnp.asarray(depth), jnp.asarray(gt[:-1]))
