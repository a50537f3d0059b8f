"""Point-cloud ops and the kNN search against NumPy brute force and analytic surfaces (planes, spheres)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import analytic
from pcal_jax import knn, native, pointcloud


def brute_force_sq(query, ref):
    """All squared distances (Q, N) in float64."""
    q, r = np.asarray(query, np.float64), np.asarray(ref, np.float64)
    return ((q[:, None, :] - r[None, :, :]) ** 2).sum(-1)


@pytest.fixture(scope="module")
def clouds():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(60, 3)).astype(np.float32)
    ref[40:50] = ref[:10]  # exact duplicates
    query = rng.normal(size=(75, 3)).astype(np.float32)
    query[:5] = ref[:5]  # queries sitting exactly on reference points
    ref_valid = rng.random(60) > 0.3
    ref_valid[:5] = True
    return jnp.asarray(query), jnp.asarray(ref), jnp.asarray(ref_valid)


@pytest.fixture(scope="module")
def knn_jit():
    return jax.jit(knn.knn, static_argnums=2, static_argnames=("chunk", "backend"))


@pytest.mark.parametrize("chunk", [16, 1024])  # 16: padded, sequential chunks; 1024: one block
def test_knn_matches_numpy_argsort(clouds, knn_jit, chunk):
    query, ref, ref_valid = clouds
    k = 6
    sq, idx = knn_jit(query, ref, k, ref_valid=ref_valid, chunk=chunk)
    full = brute_force_sq(query, ref)
    full[:, ~np.asarray(ref_valid)] = np.inf
    order = np.argsort(full, axis=1, kind="stable")[:, :k]
    expected = np.take_along_axis(full, order, axis=1)
    np.testing.assert_allclose(sq, expected, rtol=1e-5, atol=1e-6)
    idx = np.asarray(idx)
    assert np.asarray(ref_valid)[idx].all(), "an invalid reference was returned"
    # The indices name points at those distances (ties between duplicates may swap).
    np.testing.assert_allclose(np.take_along_axis(full, idx, axis=1), expected, rtol=1e-5, atol=1e-6)
    assert (np.asarray(sq)[:5, 0] == 0).all()  # coincident points: exactly 0


def test_chunked_equals_unchunked_with_gradients(clouds):
    query, ref, ref_valid = clouds

    def total(query, ref, chunk):
        sq, _ = knn.knn(query, ref, 4, ref_valid=ref_valid, chunk=chunk)
        return jnp.sum(sq)

    grad = jax.jit(jax.value_and_grad(total, argnums=(0, 1)), static_argnums=2)
    (v1, g1), (v2, g2) = grad(query, ref, 7), grad(query, ref, 4096)
    np.testing.assert_allclose(v1, v2, rtol=1e-6)
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # Gradient of a squared distance at coincident points is 0, not NaN (no norm of differences).
    assert all(np.isfinite(np.asarray(g)).all() for g in g1)


def test_knn_with_fewer_valid_references_than_k(knn_jit):
    ref = jnp.arange(30, dtype=jnp.float32).reshape(10, 3)
    ref_valid = jnp.zeros(10, bool).at[jnp.array([2, 7, 9])].set(True)
    sq, idx = knn_jit(ref[:4], ref, 5, ref_valid=ref_valid, chunk=1024)
    assert np.isfinite(np.asarray(sq)[:, :3]).all()
    assert np.isinf(np.asarray(sq)[:, 3:]).all() and (np.asarray(idx)[:, 3:] == -1).all()
    assert set(np.asarray(idx)[:, :3].ravel()) == {2, 7, 9}


def test_knn_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        knn.knn(jnp.zeros((4, 2)), jnp.zeros((5, 3)), 1)
    with pytest.raises(ValueError, match="k must be"):
        knn.knn(jnp.zeros((4, 3)), jnp.zeros((5, 3)), 6)
    with pytest.raises(TypeError, match="boolean"):
        knn.knn(jnp.zeros((4, 3)), jnp.zeros((5, 3)), 1, ref_valid=jnp.ones(5))
    with pytest.raises(ValueError, match="ref_grid"):
        knn.knn(jnp.zeros((4, 3)), jnp.zeros((8 * 16, 3)), 1, ref_grid=(8, 15))  # 120 pixels, 128 points


# ------------------------------------------------------------------ kNN backends


def test_knn_backends_are_the_documented_ones():
    assert set(knn.BACKENDS) == {"auto", "brute", "grid", "grid_xla"}


@pytest.mark.parametrize("backend", ["brute", "grid", "grid_xla", "auto"])
def test_knn_rejects_an_unknown_backend_and_a_grid_search_without_a_grid(backend):
    q, r = jnp.zeros((4, 3)), jnp.ones((8 * 16, 3))
    with pytest.raises(ValueError, match=r"unknown kNN backend 'kd_tree'.*brute.*grid_xla"):
        knn.knn(q, r, 2, ref_grid=(8, 16), backend="kd_tree")
    if backend.startswith("grid"):
        with pytest.raises(ValueError, match=rf"backend '{backend}' needs ref_grid"):
            knn.knn(q, r, 2, backend=backend)
    else:  # brute force and "auto" need no layout
        sq, _ = knn.knn(q, r, 2, backend=backend)
        np.testing.assert_allclose(np.asarray(sq), 3.0)


@pytest.fixture(scope="module")
def panorama_cloud():
    """A 32×64 panorama's cloud (an analytic box room, row major) with invalid pixels — a
    masked-out block (empty tiles) and scattered holes — and queries around it: the room
    seen from a moved camera, far outliers, and queries sitting on valid reference points."""
    height, width = 32, 64
    rays = analytic.rays(height, width)
    lo, hi = np.array([-2.5, -2.0, -1.4]), np.array([3.0, 2.5, 1.3])
    depth = analytic.box_range(rays, np.zeros(3), lo, hi)
    ref = (rays * depth[..., None]).reshape(-1, 3)
    rng = np.random.default_rng(4)
    ok = rng.random((height, width)) > 0.1
    ok[:12, 20:40] = False  # whole tiles without a valid point
    ok = ok.reshape(-1)
    moved = (rays * analytic.box_range(rays, np.array([0.4, -0.3, 0.2]), lo, hi)[..., None]).reshape(-1, 3)
    query = np.concatenate([
        moved[rng.choice(moved.shape[0], 200, replace=False)] + np.array([0.4, -0.3, 0.2]),
        rng.normal(scale=20.0, size=(10, 3)),  # far outside the room
        ref[np.flatnonzero(ok)[:10]],  # on reference points
    ])
    return (jnp.asarray(query, jnp.float32), jnp.asarray(ref, jnp.float32), jnp.asarray(ok), (height, width))


@pytest.mark.parametrize("backend", ["brute", "grid", "grid_xla", "auto"])
@pytest.mark.parametrize("chunk", [64, 1024])  # 64: padded sequential blocks; 1024: one block
def test_every_backend_returns_the_numpy_brute_force_neighbours_on_a_panorama(panorama_cloud, backend, chunk):
    query, ref, ok, grid = panorama_cloud
    k = 7
    sq, idx = jax.jit(lambda q, r, v: knn.knn(q, r, k, ref_valid=v, chunk=chunk, ref_grid=grid, backend=backend))(
        query, ref, ok)
    full = brute_force_sq(query, ref)
    full[:, ~np.asarray(ok)] = np.inf
    want = np.sort(full, axis=1)[:, :k]
    np.testing.assert_allclose(np.asarray(sq), want, rtol=1e-5, atol=1e-6)
    idx = np.asarray(idx)
    assert np.asarray(ok)[idx].all(), "an invalid reference was returned"
    # The indices name points at exactly those distances (ties may swap), nearest first.
    np.testing.assert_allclose(np.take_along_axis(full, idx, axis=1), want, rtol=1e-5, atol=1e-6)
    assert (np.asarray(sq)[-10:, 0] == 0).all()


def test_grid_backends_with_fewer_valid_references_than_k():
    # Three valid points in an 8 × 16 grid: the other slots are inf / -1 for every backend.
    ref = jnp.asarray(np.random.default_rng(2).normal(size=(8 * 16, 3)), jnp.float32)
    ok = jnp.zeros(8 * 16, bool).at[jnp.array([3, 70, 127])].set(True)
    for backend in ("brute", "grid", "grid_xla"):
        sq, idx = knn.knn(ref[:5], ref, 5, ref_valid=ok, ref_grid=(8, 16), backend=backend)
        assert np.isfinite(np.asarray(sq)[:, :3]).all() and np.isinf(np.asarray(sq)[:, 3:]).all(), backend
        assert (np.asarray(idx)[:, 3:] == -1).all() and set(np.asarray(idx)[:, :3].ravel()) == {3, 70, 127}


def test_auto_backend_picks_the_grid_search_only_from_grid_min_points(monkeypatch):
    # Spies on the two searches record which one knn() calls: "auto" must pick the grid search
    # exactly when a grid is given and N >= GRID_MIN_POINTS, brute force otherwise.
    width = 64
    assert knn.GRID_MIN_POINTS % width == 0
    rows = knn.GRID_MIN_POINTS // width
    calls = []
    real_grid, real_brute = knn._select_neighbours_grid, knn._select_neighbours
    monkeypatch.setattr(knn, "_select_neighbours_grid", lambda *a: (calls.append("grid"), real_grid(*a))[1])
    monkeypatch.setattr(knn, "_select_neighbours", lambda *a: (calls.append("brute"), real_brute(*a))[1])
    cases = [
        ((rows, width), True, "auto", "grid"),  # exactly GRID_MIN_POINTS
        ((rows + 1, width), True, "auto", "grid"),
        ((rows - 1, width), True, "auto", "brute"),  # one row short
        ((rows, width), False, "auto", "brute"),  # no layout: no grid search
        ((rows, width), True, "brute", "brute"),  # an explicit backend overrides the rule
        ((2, 8), True, "grid", "grid"),
    ]
    for (height, w), with_grid, backend, want in cases:
        calls.clear()
        q, r = jnp.zeros((8, 3)), jnp.zeros((height * w, 3))
        grid = (height, w) if with_grid else None
        jax.eval_shape(lambda q, r: knn.knn(q, r, 4, ref_grid=grid, backend=backend), q, r)
        assert calls == [want], ((height, w), with_grid, backend, calls)


@pytest.mark.skipif(not native.available(), reason="native kernels not built here")
def test_auto_backend_lowers_to_the_native_kernel_only_from_grid_min_points():
    # The same rule seen in the compiled program: the native custom call appears at N = GRID_MIN_POINTS,
    # not one row below it, and not without a grid.
    width = 64
    rows = knn.GRID_MIN_POINTS // width
    q = jnp.zeros((8, 3))

    def lowered(height, grid=True):
        fn = jax.jit(lambda q, r: knn.knn(q, r, 4, ref_grid=(height, width) if grid else None))
        return fn.lower(q, jnp.zeros((height * width, 3))).as_text()

    assert "pcal_grid_knn" in lowered(rows)
    assert "pcal_grid_knn" not in lowered(rows - 1)
    assert "pcal_grid_knn" not in lowered(rows, grid=False)


def numpy_chamfer(x, y, x_valid, y_valid, max_sq):
    d = brute_force_sq(x, y)[np.asarray(x_valid)][:, np.asarray(y_valid)]
    nearest = d.min(axis=1)
    kept = nearest[nearest < max_sq]
    return kept.mean() if kept.size else 0.0


def test_chamfer_matches_numpy(clouds):
    query, ref, ref_valid = clouds
    x_valid = jnp.asarray(np.arange(75) % 4 != 0)
    chamfer = jax.jit(pointcloud.chamfer, static_argnames=("symmetric", "chunk"))
    for max_sq in (0.5, 1e9):
        got = chamfer(query, ref, x_valid=x_valid, y_valid=ref_valid, max_sq_dist=max_sq, chunk=16)
        want = numpy_chamfer(query, ref, x_valid, ref_valid, max_sq)
        np.testing.assert_allclose(got, want, rtol=1e-5)
    got = chamfer(query, ref, x_valid=x_valid, y_valid=ref_valid, max_sq_dist=0.5, symmetric=True, chunk=16)
    want = numpy_chamfer(query, ref, x_valid, ref_valid, 0.5) + numpy_chamfer(ref, query, ref_valid, x_valid, 0.5)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    # Nothing within the threshold, or nothing valid: 0, with a finite gradient.
    far = chamfer(query + 100.0, ref, x_valid=x_valid, y_valid=ref_valid, max_sq_dist=0.5, chunk=16)
    assert float(far) == 0.0
    none_valid = lambda x: pointcloud.chamfer(x, ref, y_valid=jnp.zeros(60, bool), chunk=16)
    value, g = jax.jit(jax.value_and_grad(none_valid))(query)
    assert float(value) == 0.0 and np.isfinite(np.asarray(g)).all()


def test_subsample_without_replacement():
    rng = np.random.default_rng(1)
    points = jnp.asarray(rng.normal(size=(200, 3)), jnp.float32)
    valid = jnp.asarray(rng.random(200) > 0.25)
    weights = jnp.asarray(rng.random(200), jnp.float32).at[:20].set(0.0)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def draw(key, num_valid_mask):
        return pointcloud.subsample(key, points, num_valid_mask, 64, weights=weights)

    for seed in range(3):
        out, ok = draw(jax.random.PRNGKey(seed), valid)
        assert bool(ok.all())
        # Distinct, valid, non-zero-weight source points.
        match = np.all(np.asarray(out)[:, None, :] == np.asarray(points)[None], axis=-1)
        src = match.argmax(axis=1)
        assert len(set(src)) == 64
        assert np.asarray(valid)[src].all() and (src >= 20).all()
    # Fewer drawable points than requested: the extra slots are flagged invalid.
    few = jnp.zeros(200, bool).at[jnp.arange(20, 30)].set(True)
    _, ok = draw(jax.random.PRNGKey(5), few)
    assert int(ok.sum()) == 10
    with pytest.raises(ValueError, match="without replacement"):
        pointcloud.subsample(jax.random.PRNGKey(0), points, valid, 201)


def test_subsample_is_proportional_to_weights():
    # With replacement the draws are i.i.d. categorical: frequencies ∝ weights.
    n = 8
    points = jnp.zeros((n, 3), jnp.float32).at[:, 0].set(jnp.arange(n, dtype=jnp.float32))
    weights = jnp.arange(n, dtype=jnp.float32)  # weight 0 for point 0
    valid = jnp.ones(n, bool).at[3].set(False)
    draw = jax.jit(pointcloud.subsample, static_argnums=3, static_argnames="replace")
    out, ok = draw(jax.random.PRNGKey(0), points, valid, 20000, weights=weights, replace=True)
    src = np.asarray(out)[:, 0].round().astype(int)
    counts = np.bincount(src, minlength=n) / len(src)
    expected = np.asarray(weights) * np.asarray(valid)
    expected /= expected.sum()
    np.testing.assert_allclose(counts, expected, atol=0.01)
    assert bool(ok.all())
    _, ok = draw(jax.random.PRNGKey(1), points, jnp.zeros(n, bool), 20000, weights=weights, replace=True)
    assert not bool(ok.any())  # nothing drawable: every slot flagged


def plane_points(n, normal, offset, rng):
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [0.3, 0.5, 0.8])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-2, 2, size=(n, 2))
    return (offset * normal + uv[:, :1] * a + uv[:, 1:] * b).astype(np.float32), normal


@pytest.fixture(scope="module")
def normals_jit():
    return jax.jit(pointcloud.estimate_normals, static_argnums=1)


def test_normals_of_a_plane_are_its_normal_facing_the_camera(normals_jit):
    rng = np.random.default_rng(2)
    points, normal = plane_points(300, np.array([0.2, -0.4, 0.9]), 1.5, rng)
    got = np.asarray(normals_jit(jnp.asarray(points), 15))
    # The plane is n·p = 1.5 > 0, so "toward the origin" is −n.
    np.testing.assert_allclose(got, np.broadcast_to(-normal, got.shape), atol=1e-4)


def test_normals_of_a_sphere_are_radial(normals_jit):
    n = 600  # Fibonacci sphere of radius 2 around the camera
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    radial = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)
    got = np.asarray(normals_jit(jnp.asarray(2.0 * radial, jnp.float32), 15))
    cos = np.sum(got * -radial, axis=-1)  # oriented toward the centre (the camera)
    assert cos.min() > 0.995, cos.min()


def test_normals_mask_and_gradient_are_finite_in_degenerate_cases():
    # A regular grid on a plane (equal in-plane eigenvalues: JAX's own eigh derivative is NaN
    # there), duplicated points, and invalid points.
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 6), np.linspace(-1, 1, 6)), -1).reshape(-1, 2)
    grid = np.concatenate([g, -np.ones((36, 1))], axis=1)
    points = jnp.asarray(np.concatenate([grid, grid[:4], np.zeros((4, 3))]), jnp.float32)
    valid = jnp.ones(44, bool).at[40:].set(False)
    normals = jax.jit(pointcloud.estimate_normals, static_argnums=1)(points, 9, valid=valid)
    np.testing.assert_allclose(np.asarray(normals)[:40], np.tile([0, 0, 1.0], (40, 1)), atol=1e-5)
    assert (np.asarray(normals)[40:] == 0).all()

    def loss(p):
        n = pointcloud.estimate_normals(p, 9, valid=valid)
        return jnp.sum(n * jnp.array([0.3, -0.2, 1.0])) + jnp.sum(n[:, 0] ** 2)

    grad = jax.jit(jax.grad(loss))(points)
    assert np.isfinite(np.asarray(grad)).all()
    # Only two valid points: no plane anywhere, zero normals, finite gradient.
    two = jnp.zeros(44, bool).at[:2].set(True)
    first_components = lambda p: pointcloud.estimate_normals(p, 9, valid=two)[:, 0].sum()
    normals, grad = jax.jit(jax.value_and_grad(first_components))(points)
    assert float(normals) == 0.0 and np.isfinite(np.asarray(grad)).all()
    naive = jax.jit(jax.grad(lambda c: jnp.linalg.eigh(c)[1][:, 0].sum()))(jnp.diag(jnp.array([0.0, 1.0, 1.0])))
    assert not np.isfinite(np.asarray(naive)).all(), "premise: plain eigh has a NaN gradient here"


def test_smallest_eigenvector_derivative():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 3))
    cov = jnp.asarray(a @ a.T + np.diag([0.1, 0.5, 1.0]))
    # Numerical derivative (finite differences) and JAX's eigh derivative where it is defined.
    check_grads(jax.jit(pointcloud.smallest_eigenvector), (cov,), order=1, modes=("fwd", "rev"), atol=2e-2, rtol=2e-2)
    direction = jnp.asarray(rng.normal(size=(3, 3)), jnp.float32)
    jvp = jax.jit(lambda f, c, t: jax.jvp(f, (c,), (t,))[1], static_argnums=0)
    ours = jvp(pointcloud.smallest_eigenvector, cov, direction)
    theirs = jvp(lambda c: jnp.linalg.eigh(c)[1][:, 0], cov, direction)
    np.testing.assert_allclose(ours, theirs, atol=1e-4)
