"""pcal_jax.native: the grid kNN custom call against the XLA-ops search and NumPy brute force.

The brute-force comparisons on a synthetic panorama cloud (empty tiles, far queries, queries
on points, fewer valid points than k) run for both searches in
``tests/test_bench.py::test_grid_knn_equals_numpy_brute_force``; here the native search is
checked on the clouds the losses search (views of a rendered room), under vmap, jit and
grad, for retracing, for which platforms get it, and for the fallback when it cannot be built.
``knn.knn`` runs it for ``backend="grid"`` (and for "auto" from ``knn.GRID_MIN_POINTS`` grid
points), so the small grids here name the backend.
"""

from __future__ import annotations

import os
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.bench.inputs import rendered_batch
from pcal_jax import knn, losses, native, pointcloud, sphere, warp

H, W, K = 32, 64, 15


def test_the_kernel_builds_where_a_compiler_exists():
    if native._compiler() is None:
        pytest.skip("no C++ compiler on this machine: the XLA search is used (tested elsewhere)")
    assert native.available(), native._state.get("error")
    assert native.build() == native.build()  # cached: the same library, not rebuilt
    assert native.enabled()
    with native.disabled():
        assert not native.enabled()


needs_native = pytest.mark.skipif(not native.available(), reason="native kernels not built here")


def _make_views(height, width):
    """Queries of one rendered panorama moved into 4 synthetic views, and the views' clouds."""
    images, depths = rendered_batch(1, height, width, seed=7)
    image, depth = jnp.asarray(images[0]), jnp.asarray(depths[0])
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    poses = [warp.sample_relative_pose(k, max_translation=0.75) for k in keys]
    rotation, translation = jnp.stack([p[0] for p in poses]), jnp.stack([p[1] for p in poses])
    _, view_depth, view_valid = jax.vmap(lambda r, t: warp.synthesize_view(image, depth, r, t))(rotation, translation)
    view_depth = view_depth * 1.07  # a prediction error: queries sit off the views' surfaces
    src = sphere.depth_to_points(depth).reshape(-1, 3)
    p, _ = pointcloud.subsample(jax.random.PRNGKey(1), src, depth.reshape(-1) > 0, 300)
    queries = jax.vmap(lambda r, t: warp.transform_points(p, r, t))(rotation, translation)
    clouds = jax.vmap(lambda d: sphere.depth_to_points(d).reshape(-1, 3))(view_depth)
    ok = (view_valid & (view_depth > 0)).reshape(4, -1)
    return dict(depth=depth, view_depth=view_depth, view_valid=view_valid, rotation=rotation,
                translation=translation, queries=queries, clouds=clouds, ok=ok)


@pytest.fixture(scope="module")
def views():
    return _make_views(H, W)


@pytest.fixture(scope="module")
def large_views():
    """Views of a 64 × 128 panorama: N = 8192 >= knn.GRID_MIN_POINTS, so the losses' "auto"
    search is the grid one (at 32 × 64 it is brute force and the kernel is never called)."""
    assert 64 * 128 >= knn.GRID_MIN_POINTS > H * W
    return _make_views(64, 128)


def _search(q, r, v):
    return jax.vmap(lambda a, b, c: knn.knn(a, b, K, ref_valid=c, chunk=64, ref_grid=(H, W), backend="grid"))(q, r, v)


@needs_native
def test_native_search_is_the_xla_search_and_the_brute_force_one(views):
    args = (views["queries"], views["clouds"], views["ok"])
    sq, idx = jax.jit(_search)(*args)
    assert "pcal_grid_knn" in jax.jit(_search).lower(*args).as_text()
    with native.disabled():
        xla = jax.jit(lambda *a: _search(*a))  # a new function: jit reuses a function's traces
        assert "pcal_grid_knn" not in xla.lower(*args).as_text()
        sq_x, idx_x = xla(*args)
    np.testing.assert_array_equal(idx, idx_x)  # the same neighbours in the same order
    np.testing.assert_array_equal(sq, sq_x)
    q, r, ok = (np.asarray(a, np.float64) for a in args)
    full = ((q[:, :, None] - r[:, None]) ** 2).sum(-1)
    full[~ok.astype(bool)[:, None, :].repeat(q.shape[1], 1)] = np.inf
    want = np.sort(full, axis=-1)[..., :K]
    np.testing.assert_allclose(np.asarray(sq), want, rtol=1e-5, atol=1e-7)


@needs_native
def test_losses_and_gradients_are_those_of_the_xla_search(large_views):
    views = large_views
    options = losses.ChamferNormalOptions(num_points=256, chunk=64)

    def loss(depth, view_depth):
        cham, normal = losses.chamfer_normal_loss(
            jax.random.PRNGKey(3), depth, view_depth, views["view_valid"], views["rotation"], views["translation"],
            options=options)
        return jnp.sum(cham + normal)

    args = (views["depth"], views["view_depth"])
    native_fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    assert "pcal_grid_knn" in native_fn.lower(*args).as_text()  # the loss really runs the kernel
    value, grads = native_fn(*args)
    with native.disabled():
        xla = jax.jit(jax.value_and_grad(lambda *a: loss(*a), argnums=(0, 1)))
        assert "pcal_grid_knn" not in xla.lower(*args).as_text()
        value_x, grads_x = xla(*args)
    np.testing.assert_allclose(value, value_x, rtol=1e-6)
    for a, b in zip(grads, grads_x):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8)
    assert np.isfinite(np.asarray(grads[1])).all()


@needs_native
def test_the_search_compiles_once_for_new_values(views):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def search(q, r, v):
        return _search(q, r, v)

    a = search(views["queries"], views["clouds"], views["ok"])
    b = search(views["queries"] + 0.01, views["clouds"], views["ok"])
    assert not np.array_equal(np.asarray(a[0]), np.asarray(b[0]))


def test_more_neighbours_than_the_kernel_keeps_use_the_xla_search():
    r = jnp.asarray(np.random.default_rng(1).normal(size=(8 * 16, 3)), jnp.float32)
    fn = jax.jit(lambda q, r: knn.knn(q, r, native.MAX_K + 1, ref_grid=(8, 16), backend="grid"))
    assert "pcal_grid_knn" not in fn.lower(r[:4], r).as_text()
    sq, _ = fn(r[:4], r)
    full = ((np.asarray(r[:4], np.float64)[:, None] - np.asarray(r, np.float64)[None]) ** 2).sum(-1)
    np.testing.assert_allclose(np.asarray(sq), np.sort(full, axis=1)[:, :native.MAX_K + 1], rtol=1e-5, atol=1e-7)


def test_only_cpu_programs_call_the_kernel():
    q, r, v = jnp.zeros((20, 3)), jnp.ones((16 * 32, 3)), jnp.ones((16 * 32,), bool)
    fn = jax.jit(lambda q, r, v: knn.knn(q, r, 5, ref_valid=v, ref_grid=(16, 32), backend="grid"))
    gpu = jax.export.export(fn, platforms=("cuda",))(q, r, v)
    assert "pcal_grid_knn" not in gpu.mlir_module()  # other platforms get the XLA-ops search
    assert ("pcal_grid_knn" in fn.lower(q, r, v).as_text()) == native.enabled()


def test_a_failed_build_falls_back_to_the_xla_search(tmp_path):
    # A compiler that fails: available() is False with a warning, and the search still works.
    code = (
        "import warnings, numpy as np, jax.numpy as jnp\n"
        "from pcal_jax import knn, native\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    ok = native.available()\n"
        "assert not ok and any('XLA kNN search' in str(w.message) for w in caught), caught\n"
        "r = jnp.asarray(np.random.default_rng(0).normal(size=(8 * 16, 3)), jnp.float32)\n"
        "sq, idx = knn.knn(r[:5], r, 3, ref_grid=(8, 16), backend='grid')\n"
        "assert (np.asarray(idx)[:, 0] == np.arange(5)).all() and (np.asarray(sq)[:, 0] == 0).all()\n"
        "print('fallback ok')\n"
    )
    env = dict(os.environ, CXX="false", PCAL_NATIVE_CACHE=str(tmp_path))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "fallback ok" in done.stdout, done.stderr[-2000:]
    assert not list(tmp_path.glob("*.so"))  # nothing half-built left behind
