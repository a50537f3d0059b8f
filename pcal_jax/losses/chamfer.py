"""Chamfer (Eq. 2) and normal (Eq. 3) losses between D̂ and a synthetic view's prediction: one entry.

``chamfer_normal_loss`` compares the current prediction D̂ on an image, moved into a
synthetic view's camera, with the network's prediction D_warp on that view. Both terms
share one draw of D̂'s points and one kNN search; with N views of one image (arrays stacked
on a leading axis) the draw and D̂'s PCA normals are computed once for all of them.
Options live in one frozen ``ChamferNormalOptions``; the result is a ``ChamferNormal`` pair.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from pcal_jax import pointcloud, sphere, validate, warp
from pcal_jax.knn import dot3, knn
from pcal_jax.losses.common import Array, check_depth, check_mask, masked_mean


@dataclasses.dataclass(frozen=True)
class ChamferNormalOptions:
    """Options of ``chamfer_normal_loss``.

    num_points: M query points of D̂ drawn by solid angle (∝ cos latitude) without
      replacement (min(M, H·W) is used); every valid pixel of the view is a reference.
    num_neighbors: k of D̂'s PCA normals and of the point-to-plane pairs (official: 15).
    max_sq_dist: pairs whose nearest squared distance is not below this (m²) are ignored
      (the official code's outlier cut, 0.5).
    chunk: kNN queries per block (memory, not maths).
    scale_invariant: a departure from the paper, off by default: divide the Chamfer term
      by r² and the normal term by r, r² the solid-angle-weighted mean squared range of D̂
      and D_warp (with gradient). In metres, shrinking both predictions by s scales the
      residual noise by s², so the plain losses reward a smaller scene (docs/decisions.md).
    """

    num_points: int = 4096
    num_neighbors: int = 15
    max_sq_dist: float = 0.5
    chunk: int = 1024
    scale_invariant: bool = False

    def __post_init__(self):
        """Types and ranges of every field (``validate``): InvalidValue naming the field and value."""
        for name in ("num_points", "num_neighbors", "chunk"):
            validate.number(f"ChamferNormalOptions.{name}", getattr(self, name), integer=True, positive=True)
        # PCA needs 3 points to define a plane (pointcloud.estimate_normals).
        validate.number("ChamferNormalOptions.num_neighbors", self.num_neighbors, integer=True, low=3)
        # inf keeps every pair (no outlier cut).
        validate.number("ChamferNormalOptions.max_sq_dist", self.max_sq_dist, positive=True, finite=False)
        validate.flag("ChamferNormalOptions.scale_invariant", self.scale_invariant)


class ChamferNormal(NamedTuple):
    """chamfer (m², or unitless when scale-invariant) and normal (m) terms; () per view."""

    chamfer: Array
    normal: Array


# The subsampling key is the first of three splits of the loss's key (the other two are
# unused), so a given key draws the same points in every version of the loss.
_KEY_SPLITS = 3


def _query_points(key: Array, depth: Array, valid: Array, num_points: int):
    """M points of D̂ drawn by solid angle, in D̂'s own frame: ``(p (M, 3), p_valid (M,))``,
    and D̂'s whole cloud ``(src (H·W, 3), src_valid)`` (the normals' reference)."""
    height, width = depth.shape
    num = min(int(num_points), height * width)
    key_points = jax.random.split(key, _KEY_SPLITS)[0]
    src = sphere.depth_to_points(depth).reshape(-1, 3)
    src_valid = valid.reshape(-1)
    p, p_valid = pointcloud.subsample(key_points, src, src_valid, num, weights=_solid_angle_weights(height, width))
    return p, p_valid, src, src_valid


def _solid_angle_weights(height: int, width: int) -> Array:
    # Solid angle of a pixel ∝ cos(latitude): weight by it so the sphere is sampled evenly.
    _, lat = sphere.pixel_lonlat(height, width)
    return jnp.cos(lat).reshape(-1)


def _mean_sq_range(depth: Array, valid: Array) -> Array:
    """Solid-angle-weighted mean of depth² over ``valid`` pixels of an (H, W) range map; ()."""
    _, lat = sphere.pixel_lonlat(*depth.shape)
    weight = jnp.where(valid, jnp.cos(lat), 0.0)
    return jnp.sum(weight * jnp.square(depth)) / jnp.maximum(jnp.sum(weight), 1e-12)


def _transform_normals(normals: Array, rotation: Array) -> Array:
    """Normals (M, 3) of D̂'s planes in the view frame ``p ↦ Rᵀ (p − t)``: ``R⁻¹ n``, unit.

    A plane n·p = c becomes (R⁻¹ n)·p' = c'. For a rigid pose R⁻¹ = Rᵀ and this is the PCA
    normal of the moved cloud exactly (kNN and covariance eigenvectors commute with a rigid
    motion); for a stretch (R = diag(k, k, 1), not rigid) it is the stretched plane's normal,
    which the PCA normal of the stretched neighbourhood equals where the surface is locally
    planar. Zero normals stay zero.
    """
    inverse = jnp.linalg.inv(rotation)
    # By component (see knn.dot3): row-wise n ↦ R⁻¹ n.
    out = normals[:, 0:1] * inverse[:, 0] + normals[:, 1:2] * inverse[:, 1] + normals[:, 2:3] * inverse[:, 2]
    norm_sq = dot3(out, out)
    return out * jnp.where(norm_sq > 0, jax.lax.rsqrt(jnp.where(norm_sq > 0, norm_sq, 1.0)), 0.0)[:, None]


def _view_terms(p, p_valid, source_normals, depth, view_depth, view_valid, rotation, translation,
                options: ChamferNormalOptions) -> ChamferNormal:
    """Both terms of one view from D̂'s shared query points ``p`` and their normals."""
    x = warp.transform_points(p, rotation, translation)  # Rᵀ (p − t)
    y = sphere.depth_to_points(view_depth).reshape(-1, 3)
    y_valid = (view_valid & (view_depth > 0)).reshape(-1)
    sq, idx = knn(x, y, options.num_neighbors, ref_valid=y_valid, chunk=options.chunk, ref_grid=depth.shape)
    nearest = sq[:, 0]
    used = p_valid & (nearest < options.max_sq_dist)  # inf (no valid y) fails the test too
    chamfer = masked_mean(nearest, used)
    normals = _transform_normals(source_normals, rotation)
    has_normal = jnp.any(source_normals != 0, axis=-1)
    neighbours = y[jnp.maximum(idx, 0)]  # (M, k, 3); empty slots masked below
    offsets = jnp.where(jnp.isfinite(sq)[..., None], neighbours - x[:, None, :], 0.0)
    # By component: a reduce over the size-3 axis becomes a batched GEMM of 3-vectors on CPU
    # (knn.dot3), several times slower forward and backward.
    plane_dist = jnp.abs(dot3(normals[:, None, :], offsets))
    pairs = (used & has_normal)[:, None] & jnp.isfinite(sq)
    normal = masked_mean(plane_dist, pairs)
    if options.scale_invariant:
        # r² = mean squared range of both clouds, with gradient: scaling both predictions by s
        # scales the residual noise by s and r by s, so only the (1/s − 1)·t term, set by the
        # view's metric translation, depends on s — no reward for shrinking the scene.
        scale_sq = 0.5 * (_mean_sq_range(depth, depth > 0) + _mean_sq_range(view_depth, view_valid & (view_depth > 0)))
        scale_sq = jnp.maximum(scale_sq, 1e-6)
        chamfer = chamfer / scale_sq
        normal = normal / jnp.sqrt(scale_sq)
    return ChamferNormal(chamfer, normal)


def chamfer_normal_loss(
    key: Array,
    depth: Array,
    view_depth: Array,
    view_valid: Array,
    rotation: Array,
    translation: Array,
    *,
    valid: Optional[Array] = None,
    options: ChamferNormalOptions = ChamferNormalOptions(),
) -> ChamferNormal:
    """Chamfer (Eq. 2) and normal (Eq. 3) losses of D̂ against one synthetic view or N of them.

    X = the M subsampled points of D̂ moved into the view camera (``Rᵀ (p − t)``), Y = every
    valid point of D_warp, X' the x whose nearest squared distance is below
    ``options.max_sq_dist``:

    * Chamfer: ``mean_{x ∈ X'} min_{y ∈ Y} |x − y|²`` — one direction, X → Y, as in the
      official code (which also multiplies by 2: put that factor in the loss weight);
    * normal: ``mean |n_x · (y_j − x)|`` over x ∈ X' and its k = ``num_neighbors`` nearest
      y_j, n_x the PCA normal of x's k nearest points of D̂ (computed in D̂'s frame and moved
      by ``R⁻¹ n``; gradient flows through the normals too).

    One kNN search (k neighbours, Chamfer uses the first) serves both terms. With N views
    the M points and their normals are drawn once and shared (views of one image share D̂).

    Args:
      key: PRNG key of the point subsampling.
      depth: (H, W) prediction D̂ on the original image (gradient flows); 0 = invalid.
      view_depth: (H, W) prediction D_warp on the view, or (N, H, W) for N views (gradient flows).
      view_valid: boolean mask of the view's valid pixels, shaped like ``view_depth``.
      rotation: (3, 3) [or (N, 3, 3)] any invertible linear map R of the view transform
        ``p ↦ Rᵀ (p − t)``: for a relative pose the new camera's orientation; for a pano
        stretch by k used as a view ``diag(k, k, 1)`` with t = 0 (``stretch.stretch_transform``).
      translation: (3,) [or (N, 3)] the view camera's position t in D̂'s frame (metres).
      valid: optional (H, W) boolean mask restricting D̂'s pixels (and-ed with D̂ > 0).
      options: ``ChamferNormalOptions``.

    Returns:
      ``ChamferNormal(chamfer, normal)``: () each for one view, (N,) each for N views.
    """
    check_depth("depth", depth)
    single = view_depth.ndim == 2
    if single:
        view_depth, view_valid, rotation, translation = (
            view_depth[None], view_valid[None], rotation[None], translation[None])
    if view_depth.ndim != 3:
        raise ValueError(f"view_depth must be (H, W) or (N, H, W) for N views, got shape {view_depth.shape}")
    n = view_depth.shape[0]
    check_mask("view_valid", view_valid, view_depth.shape)
    if view_depth.shape[1:] != depth.shape:
        raise ValueError(f"view_depth must be {depth.shape} pixels like depth, got shape {view_depth.shape}")
    if rotation.shape != (n, 3, 3) or translation.shape != (n, 3):
        raise ValueError(f"views disagree: view_depth {view_depth.shape}, rotation {rotation.shape} "
                         f"(need ({n}, 3, 3)), translation {translation.shape} (need ({n}, 3))")
    if valid is None:
        valid = depth > 0
    else:
        check_mask("valid", valid, depth.shape)
        valid = valid & (depth > 0)
    if options.num_neighbors > depth.size:
        raise ValueError(f"num_neighbors={options.num_neighbors} exceeds the {depth.size} pixels of a {depth.shape} view")
    p, p_valid, src, src_valid = _query_points(key, depth, valid, options.num_points)
    normals = pointcloud.estimate_normals(p, options.num_neighbors, valid=p_valid, reference=src,
                                          reference_valid=src_valid, chunk=options.chunk,
                                          reference_grid=depth.shape)
    terms = jax.vmap(lambda vd, vv, r, t: _view_terms(p, p_valid, normals, depth, vd, vv, r, t, options))(
        view_depth, view_valid, rotation, translation)
    return ChamferNormal(terms.chamfer[0], terms.normal[0]) if single else terms
