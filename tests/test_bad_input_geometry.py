"""Bad input to style, views, knn and pointcloud (issue 20).

Shapes, dtypes and static arguments are refused always (under jit too, at trace time);
values (NaN points, weights, image ranges) on eager calls only, and under jit they pass
through — both tested. Where a batch is natural (``adain``, ``make_views``,
``smallest_eigenvector``) the function vmaps itself, and the batch equals the per-item calls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax import pointcloud, style, views
from pcal_jax.knn import knn
from pcal_jax.stretch import SceneSizeRule
from pcal_jax.validate import InvalidValue

KEY = jax.random.key(0)
IMAGE = jax.random.uniform(KEY, (4, 8, 3))
DEPTH = jnp.ones((4, 8))
POINTS = jax.random.normal(KEY, (12, 3))
ALL = jnp.ones(12, bool)
ONE_VIEW = views.ViewConfig(num_views=1)


@pytest.mark.parametrize("call, error, message", [
    # style
    (lambda: style.adain((IMAGE * 255).astype(jnp.uint8), IMAGE), TypeError, "adain: content must be floating point .*uint8"),
    (lambda: style.adain(IMAGE.at[0, 0, 0].set(jnp.nan), IMAGE), ValueError, r"adain: content must be finite RGB in \[0, 1\]"),
    (lambda: style.adain(IMAGE, IMAGE * 255), ValueError, r"adain: style must be RGB in \[0, 1\], got values in"),
    (lambda: style.adain(IMAGE, IMAGE[..., 0]), ValueError, r"style must be an RGB image \(H, W, 3\), got shape \(4, 8\)"),
    (lambda: style.adain(jnp.stack([IMAGE] * 2), jnp.stack([IMAGE] * 3)), ValueError, "a batch of styles must match the batch of contents"),
    (lambda: style.adain(IMAGE, IMAGE, levels=1.5), InvalidValue, r"adain: levels must be an integer >= 0, got 1\.5"),
    (lambda: style.adain(IMAGE, IMAGE, eps=-1.0), InvalidValue, r"adain: eps must be a positive finite number"),
    (lambda: style.gaussian_blur(IMAGE, 0.0), InvalidValue, r"gaussian_blur: sigma must be a positive finite number \(> 0\), got 0\.0"),
    (lambda: style.gaussian_blur(IMAGE.astype(jnp.int32), 1.0), TypeError, "gaussian_blur: image must be floating point"),
    (lambda: style.laplacian_stack(IMAGE, levels="3"), InvalidValue, "laplacian_stack: levels must be an integer >= 0, got '3'"),
    (lambda: style.channel_stats(IMAGE, eps=0), InvalidValue, "channel_stats: eps must be a positive"),
    # views
    (lambda: views.make_views(KEY, IMAGE, DEPTH, {"num_views": 1}), TypeError, "make_views: config must be a ViewConfig, got dict"),
    (lambda: views.make_views(KEY, IMAGE, DEPTH, ONE_VIEW, rule=0.8), TypeError, "make_views: rule must be a stretch.SceneSizeRule or None, got float"),
    (lambda: views.make_views(KEY, IMAGE, DEPTH, views.ViewConfig(num_views=0)), ValueError, "make_views needs num_views >= 1, got ViewConfig.num_views = 0"),
    (lambda: views.make_views(KEY, jnp.stack([IMAGE] * 2), DEPTH, ONE_VIEW), ValueError,
     r"a batch of images \(B, H, W, 3\) needs depth \(B, H, W\), got shapes \(2, 4, 8, 3\) and \(4, 8\)"),
    (lambda: views.make_views(KEY, IMAGE, -DEPTH, ONE_VIEW), ValueError, "depth must be a range map of finite values >= 0 .*negative"),
    # knn
    (lambda: knn(jnp.stack([POINTS] * 2), POINTS, 3), ValueError, r"query must be a point cloud of shape \(N, 3\), got shape \(2, 12, 3\)"),
    (lambda: knn(POINTS.tolist(), POINTS, 3), TypeError, r"query must be an array \(N, 3\), got list"),
    (lambda: knn(POINTS, POINTS, 2.5), InvalidValue, r"knn: k must be a positive integer \(> 0\), got 2\.5"),
    (lambda: knn(POINTS, POINTS, 13), ValueError, r"k must be in \[1, 12\]"),
    (lambda: knn(POINTS, POINTS, 3, chunk=0), InvalidValue, "knn: chunk must be a positive integer"),
    (lambda: knn(POINTS, POINTS, 3, ref_grid=(2, 2, 3)), ValueError, r"knn: ref_grid must be \(H, W\), got \(2, 2, 3\)"),
    (lambda: knn(POINTS, POINTS, 3, ref_grid=(-3, -4)), InvalidValue, r"knn: ref_grid\[0\] must be a positive integer"),
    (lambda: knn(POINTS, POINTS.at[5].set(jnp.nan), 3), ValueError, r"ref must hold finite points where valid, got 1 of 12 .*point 5"),
    # pointcloud
    (lambda: pointcloud.subsample(KEY, POINTS, ALL, 4, weights=-jnp.ones(12)), ValueError, "subsample: weights must be finite and >= 0, got 0 NaN, 12 negative"),
    (lambda: pointcloud.subsample(KEY, POINTS, ALL, 4.0), InvalidValue, r"subsample: num must be a positive integer .*got 4\.0"),
    (lambda: pointcloud.subsample(KEY, POINTS, ALL, 4, replace=1), InvalidValue, "subsample: replace must be True or False, got 1"),
    (lambda: pointcloud.chamfer(POINTS, POINTS, max_sq_dist=-1.0), InvalidValue, r"chamfer: max_sq_dist must be a positive number \(> 0\), got -1\.0"),
    (lambda: pointcloud.chamfer(POINTS, POINTS, max_sq_dist=jnp.float32(float("nan"))), InvalidValue, "max_sq_dist .*must not be NaN"),
    (lambda: pointcloud.chamfer(POINTS, POINTS, symmetric="no"), InvalidValue, "chamfer: symmetric must be True or False, got 'no'"),
    (lambda: pointcloud.chamfer(POINTS.at[0].set(jnp.inf), POINTS), ValueError, "x must hold finite points where valid"),
    (lambda: pointcloud.estimate_normals(POINTS, 4, reference=POINTS.at[1].set(jnp.nan)), ValueError, "reference must hold finite points where valid"),
    (lambda: pointcloud.estimate_normals(POINTS, 4.5), InvalidValue, r"estimate_normals: k must be a positive integer .*got 4\.5"),
    (lambda: pointcloud.smallest_eigenvector(jnp.eye(2)), ValueError, r"cov must be a \(3, 3\) matrix or a stack \(\.\.\., 3, 3\), got shape \(2, 2\)"),
    (lambda: pointcloud.smallest_eigenvector(jnp.array([[1.0, 5, 0], [0, 2, 0], [0, 0, 3]])), ValueError, r"cov must be symmetric, got max \|C - Cᵀ\| = 5"),
    (lambda: pointcloud.smallest_eigenvector(jnp.eye(3, dtype=jnp.int32)), TypeError, "cov must be floating point, got dtype int32"),
])
def test_entries_name_the_problem(call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_value_checks_are_eager_only_and_masked_points_are_free():
    nan_points = POINTS.at[0].set(jnp.nan)
    masked = ALL.at[0].set(False)
    # Under jit the values pass unchecked (documented): a NaN point fails the outlier cut and
    # drops out of Chamfer.
    np.testing.assert_allclose(jax.jit(pointcloud.chamfer)(nan_points, POINTS),
                               pointcloud.chamfer(POINTS, POINTS, x_valid=masked), rtol=1e-6)
    # A masked-out point may hold anything, eagerly too.
    assert bool(jnp.isfinite(pointcloud.chamfer(nan_points, POINTS, x_valid=masked)))
    sq, _ = knn(POINTS, nan_points, 3, ref_valid=masked)
    assert bool(jnp.isfinite(sq).all())
    # A NaN query point is documented, not refused: it affects its own row only.
    sq, idx = knn(nan_points, POINTS, 3)
    clean_sq, clean_idx = knn(POINTS, POINTS, 3)
    assert bool(jnp.isnan(sq[0]).all())
    np.testing.assert_array_equal(idx[1:], clean_idx[1:])
    np.testing.assert_array_equal(sq[1:], clean_sq[1:])
    # A traced cut is accepted (it cannot be read at trace time).
    assert jax.jit(lambda d: pointcloud.chamfer(POINTS, POINTS, max_sq_dist=d))(0.5).shape == ()


def test_natural_batches_equal_the_per_item_calls():
    @jax.jit  # one compile (eager dispatch op by op is the slow part of such tiny calls)
    def adain_batches(contents):
        return (style.adain(contents, IMAGE), style.adain(contents[1], IMAGE),
                style.adain(contents, contents[::-1]), style.adain(contents[0], contents[1]))

    one_style, second, paired, first = adain_batches(jnp.stack([IMAGE, IMAGE[::-1]]))
    np.testing.assert_allclose(one_style[1], second, atol=1e-6)
    np.testing.assert_allclose(paired[0], first, atol=1e-6)
    covs = jnp.stack([jnp.diag(jnp.array([3.0, 1, 2])), jnp.diag(jnp.array([1.0, 2, 3]))])
    np.testing.assert_allclose(jnp.abs(pointcloud.smallest_eigenvector(covs)), [[0, 1, 0], [1, 0, 0]], atol=1e-6)


def test_make_views_batch_is_the_per_image_calls(monkeypatch):
    # The batch path's own logic (key split, image/depth/size vmapped together) with a cheap
    # stand-in for one view: the real splat costs ~10 s of compile per trace on this machine.
    def cheap_view(key, image, depth, size, sigma, config):
        shift = jax.random.uniform(key, ())
        k = jnp.where(size.small, 1.0 / sigma, 1.0)
        return views.Views(images=image * shift, valid=depth > shift, rotation=jnp.eye(3) * k,
                           translation=jnp.zeros(3), is_stretch=size.small | size.large, k=k,
                           splat_depth=depth * shift)

    monkeypatch.setattr(views, "_one_view", cheap_view)
    config, rule = views.ViewConfig(num_views=2), SceneSizeRule()

    @jax.jit
    def batch_and_items(images, depths):
        keys = jax.random.split(KEY, 2)
        return (views.make_views(KEY, images, depths, config, rule),
                [views.make_views(keys[b], images[b], depths[b], config, rule) for b in range(2)])

    images, depths = jnp.stack([IMAGE, IMAGE[::-1]]), jnp.stack([1.5 * DEPTH, 0.5 * DEPTH])  # mid-sized, small
    batch, items = batch_and_items(images, depths)
    assert batch.images.shape == (2, 2, 4, 8, 3) and batch.is_stretch.tolist() == [[False, False], [True, True]]
    for b, one in enumerate(items):
        for got, want in zip(batch, one):
            np.testing.assert_array_equal(got[b], want)
