"""Every training objective of the method and its baselines, as pure unbatched functions.

The network is never called here except through a ``predict`` callable, so these losses
import and run without the model, the data or the experiment runner:

* ``predict(image (H, W, 3)) -> depth (H, W)``, or ``-> (depth, features)``; the losses
  that need only depth accept either form and use the first element. It must be a pure,
  traceable function (e.g. ``lambda im: model.apply(params, im)``); losses that call it
  several times batch the calls with ``jax.vmap``.
* ``depth`` arguments are the current network's prediction D̂ = F(I) on the image,
  computed (batched) by the caller; gradients flow through them unless a docstring says
  otherwise.

Notation: "‖a − b‖₂" is the *masked RMSE over the valid pixels of one panorama*,
``sqrt(mean_valid (a − b)²)``, exactly what the official code computes per image
(``((a - b)[valid] ** 2).mean().sqrt()``) — not a sum of squares. Batch with ``jax.vmap``
and average over the batch outside.

Equation numbers refer to the paper (Eqs. 1–3) and its supplementary (Eqs. 4–11). The
supplementary text was not available while writing this, so Eqs. 4–11 are implemented
from DESIGN.md §4 and the cited methods; each docstring states the equation exactly as
implemented, and what is under stop-gradient and why.
"""

from __future__ import annotations

from typing import Callable, Optional, Tuple

import jax
import jax.numpy as jnp

from pcal_jax import pointcloud, sphere, stretch, style, warp

Array = jax.Array
Predict = Callable[[Array], object]

__all__ = [
    "masked_rmse",
    "stretch_targets",
    "stretch_loss",
    "chamfer_loss",
    "normal_loss",
    "chamfer_normal_loss",
    "chamfer_normal_loss_views",
    "view_scale_ratio",
    "flip_loss",
    "drop_patches",
    "mask_loss",
    "photometric_loss",
    "pseudo_label_loss",
    "t2net_loss",
    "crdoco_loss",
    "feature_consistency_loss",
    "gt_loss",
]


# ----------------------------------------------------------------------------- checks


def _check_depth(name: str, depth: Array, shape: Optional[Tuple[int, int]] = None) -> None:
    if depth.ndim != 2:
        raise ValueError(f"{name} must be a range map (H, W), got shape {depth.shape}")
    if shape is not None and depth.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got shape {depth.shape}")
    if not jnp.issubdtype(depth.dtype, jnp.floating):
        raise TypeError(f"{name} must be floating point, got dtype {depth.dtype}")


def _check_image(name: str, image: Array, hw: Optional[Tuple[int, int]] = None) -> None:
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"{name} must be an RGB image (H, W, 3), got shape {image.shape}")
    if hw is not None and image.shape[:2] != tuple(hw):
        raise ValueError(f"{name} must be {tuple(hw)} pixels to match the depth, got shape {image.shape}")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise TypeError(f"{name} must be floating point in [0, 1], got dtype {image.dtype}")


def _check_mask(name: str, mask: Array, shape) -> None:
    if mask.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got shape {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"{name} must be a boolean mask, got dtype {mask.dtype}")


def _check_pose(rotation: Array, translation: Array) -> None:
    if rotation.shape != (3, 3):
        raise ValueError(f"rotation must be a (3, 3) linear map, got shape {rotation.shape}")
    if translation.shape != (3,):
        raise ValueError(f"translation must have shape (3,), got shape {translation.shape}")


def _depth_of(output, shape: Tuple[int, int], what: str) -> Array:
    """The depth of a ``predict`` output (a depth map, or a (depth, features) pair)."""
    depth = output[0] if isinstance(output, (tuple, list)) else output
    if depth.shape != tuple(shape):
        raise ValueError(f"{what} returned depth of shape {depth.shape}, expected {tuple(shape)}")
    return depth


def _predict_depths(predict: Predict, images: Array, what: str) -> Array:
    """``predict`` on a stack of images (N, H, W, 3) -> depths (N, H, W), one batched call."""
    return _depth_of(jax.vmap(predict)(images), images.shape[:3], what)


# --------------------------------------------------------------------------- reductions


def masked_rmse(pred: Array, target: Array, valid: Array) -> Array:
    """‖pred − target‖₂: ``sqrt(mean over valid of (pred − target)²)``; 0 if none is valid.

    NaN-free value and gradient everywhere: differences outside the mask are replaced
    *before* squaring (so an inf/NaN there cannot leak through the gradient), and the
    square root is guarded at 0 (its derivative is infinite there, e.g. pred == target).

    Args:
      pred: (...) prediction.
      target: (...) target, same shape.
      valid: (...) boolean mask, same shape.

    Returns:
      () scalar.
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred and target must have the same shape, got {pred.shape} and {target.shape}")
    _check_mask("valid", valid, pred.shape)
    diff = jnp.where(valid, pred - target, 0.0)
    count = jnp.maximum(jnp.sum(valid), 1).astype(diff.dtype)
    mse = jnp.sum(diff * diff) / count
    positive = mse > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, mse, 1.0)), 0.0)


def _masked_mean(values: Array, mask: Array) -> Array:
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1).astype(total.dtype)


def _weighted_masked_mean(values: Array, mask: Array, weights: Array) -> Array:
    """``Σ w·v / Σ w`` over ``mask`` (0 when nothing is in it); unit weights give ``_masked_mean``."""
    w = jnp.where(mask, weights, 0.0)
    total = jnp.sum(w)
    return jnp.sum(w * jnp.where(mask, values, 0.0)) / jnp.where(total > 0, total, 1.0)


# ------------------------------------------------------------------------ stretch (Eq. 1)


def _mean_depth_statistic(depth: Array, log: bool) -> Array:
    valid = depth > 0
    # log of a guarded argument: invalid pixels are 0 and would give -inf.
    values = jnp.log(jnp.where(valid, depth, 1.0)) if log else depth
    return _masked_mean(values, valid)


def stretch_targets(
    depth: Array,
    image: Array,
    predict_ref: Predict,
    *,
    delta_low: float = 1.0,
    delta_high: float = 2.5,
    sigma: float = 0.8,
    log_thresholds: bool = False,
    log_low: float = 0.1,
    log_high: float = 0.9,
) -> Tuple[Array, Array, Array]:
    """Targets of the stretch loss (Eq. 1), with the stretch factors chosen in-graph.

    ``m = mean(D̂)`` over valid pixels (or ``mean(log D̂)`` with ``log_thresholds``, the
    official code's form, thresholds ``log_low``/``log_high``). A small scene
    (``m < delta_low``) uses ``k ∈ {1/σ, 1/σ²}`` (stretch out so it looks as large as the
    training rooms), a large one (``m > delta_high``) ``k ∈ {σ, σ²}``; otherwise the loss is
    inactive. For each k the target is ``T_k = S^{1/k}(F_ref(S^k(I)))``: the frozen reference
    network's depth of the stretched image, un-stretched with the exact range correction.
    The selection is a ``jnp.where`` on traced values (no Python branching), so a vmapped
    batch picks k per sample; when inactive the targets are 0 and invalid (the reference
    network still runs: see the comment in the code for why this is not a ``lax.cond``; a
    caller that wants to skip it for a whole batch can wrap the batched call in one).

    Stop-gradient: the selection statistic and the targets — the targets come from a
    frozen network and play the role of labels, and the selection is discrete anyway.

    Args:
      depth: (H, W) current prediction D̂ on ``image``.
      image: (H, W, 3) the image I.
      predict_ref: frozen reference network, (H, W, 3) -> (H, W).
      delta_low, delta_high: thresholds on mean depth (m).
      sigma: stretch base σ.
      log_thresholds: threshold mean log depth with ``log_low``/``log_high`` instead.
      log_low, log_high: thresholds on mean log depth (the official code's 0.1 / 0.9).

    Returns:
      ``(targets (2, H, W), valid (2, H, W) bool, active ())`` with ``active`` 1.0 when a
      stretch applies and 0.0 otherwise.
    """
    _check_depth("depth", depth)
    _check_image("image", image, depth.shape)
    stat = jax.lax.stop_gradient(_mean_depth_statistic(depth, log_thresholds))
    low, high = (log_low, log_high) if log_thresholds else (delta_low, delta_high)
    small = stat < low
    large = stat > high
    active = small | large
    ks = jnp.where(
        large,
        jnp.array([sigma, sigma**2], jnp.float32),
        jnp.array([1.0 / sigma, 1.0 / sigma**2], jnp.float32),
    )

    stretched = jax.vmap(lambda k: stretch.stretch_image(image, k))(ks)
    ref = _predict_depths(predict_ref, stretched, "predict_ref")
    targets = jax.vmap(lambda d, k: stretch.stretch_depth(d, 1.0 / k))(ref, ks)
    # A select, not a ``lax.cond``: batched (the method vmaps over images) a cond runs both
    # branches anyway, and it first broadcasts every operand of its branches to the batch —
    # the reference network's weights too, so its convolutions became per-example grouped
    # convolutions: slower, and rejected by XLA's SPMD partitioner (a data-parallel step
    # failed to compile). Unbatched, this always runs the reference (2 forwards per image).
    targets = jnp.where(active, targets, 0.0)
    targets = jax.lax.stop_gradient(targets)
    valid = (targets > 0) & (depth > 0)[None] & active
    return targets, valid, active.astype(depth.dtype)


def stretch_loss(depth: Array, image: Array, predict_ref: Predict, **options) -> Array:
    """Stretch loss (Eq. 1): ``L = a · ½ Σ_{k ∈ K} ‖D̂ − S^{1/k}(F_ref(S^k(I)))‖₂``.

    K and the activity ``a ∈ {0, 1}`` are chosen from the mean predicted depth as in
    ``stretch_targets`` (which takes the same keyword-only ``options``: ``delta_low``,
    ``delta_high``, ``sigma``, ``log_thresholds``, ``log_low``, ``log_high``); the loss is
    exactly 0 for scenes with mean depth inside [δ1, δ2]. ‖·‖₂ is the masked RMSE over the
    pixels valid in both D̂ and the target. Gradient flows through ``depth`` only.

    Args:
      depth: (H, W) current prediction D̂ on ``image`` (gradient flows).
      image: (H, W, 3) the image I.
      predict_ref: frozen reference network, (H, W, 3) -> (H, W).

    Returns:
      () scalar.
    """
    targets, valid, active = stretch_targets(depth, image, predict_ref, **options)
    per_k = jax.vmap(masked_rmse, in_axes=(None, 0, 0))(depth, targets, valid)
    return active * jnp.mean(per_k)


# -------------------------------------------------------------- Chamfer / normal (Eqs. 2, 3)


# The arguments the three geometry losses share, documented once and spliced into each
# docstring by ``_geometry_doc`` (the API test reads the final docstrings).
_GEOMETRY_ARGS = """      key: PRNG key of the point subsampling.
      depth: (H, W) prediction D̂ on the original image (gradient flows); 0 = invalid.
      view_depth: (H, W) prediction D_warp on the synthetic view (gradient flows).
      view_valid: (H, W) boolean mask of the synthetic view's valid pixels.
      rotation: (3, 3) any invertible linear map R of the view transform ``p ↦ Rᵀ (p − t)``
        taking D̂'s points into the view camera. For a relative pose it is the new
        camera's orientation; for a pano stretch by k used as a synthetic view it is
        ``diag(k, k, 1)`` with t = 0 (``stretch.stretch_transform(k)``: symmetric, so Rᵀ p
        scales the scene horizontally by k, DESIGN.md §3).
      translation: (3,) the view camera's position t in D̂'s frame (metres).
      valid: optional (H, W) boolean mask restricting D̂'s pixels (and-ed with D̂ > 0).
      num_points: M, query points of D̂ drawn by solid angle (∝ cos latitude) without
        replacement; min(M, H·W) is used.
      reference_points: points of the reference clouds (the view's, and D̂'s for the query
        normals); None (default) uses every valid pixel. Sparse references add a
        nearest-neighbour noise floor that shrinks with the depth scale and so biases the
        loss toward smaller depths.
      max_sq_dist: pairs whose nearest squared distance is not below this (m²) are ignored.
      chunk: kNN query chunk size (memory O(chunk · references)).
      scale_invariant: divide the Chamfer term by r² and the normal term by r, where r² is
        the solid-angle-weighted mean squared range of D̂ and D_warp (with gradient). A
        departure from the paper, off by default: in metric units, shrinking both
        predictions by s scales the residual noise by s², so the plain losses reward a
        smaller scene; normalised, only the view's metric translation depends on s.
"""


def _geometry_doc(fn):
    fn.__doc__ = fn.__doc__.replace('      <geometry arguments>\n', _GEOMETRY_ARGS)
    return fn


def _source_clouds(key, depth, valid, num_points, reference_points):
    """D̂'s side of Eqs. 2–3, in D̂'s own camera frame (shared by every view of the image).

    Returns ``(p, p_valid)``: M points of D̂ drawn by solid angle (the queries, before the
    view transform); ``(s, s_valid)``: the D̂ cloud the query normals are estimated from
    (every valid pixel when ``reference_points`` is None, else that many drawn by solid angle);
    and the key of the view's own subsampling. kNN neighbourhoods and PCA normals are
    unchanged by a rigid motion, so the normals computed here, rotated by Rᵀ, are the moved
    cloud's (up to their sign, which the point-to-plane distance ignores).
    """
    _check_depth("depth", depth)
    if valid is None:
        valid = depth > 0
    else:
        _check_mask("valid", valid, depth.shape)
        valid = valid & (depth > 0)
    height, width = depth.shape
    num = min(int(num_points), height * width)
    key_src, key_view, key_surface = jax.random.split(key, 3)
    src = sphere.depth_to_points(depth).reshape(-1, 3)
    src_ok = valid.reshape(-1)
    weights = _solid_angle_weights(height, width)
    p, p_valid = pointcloud.subsample(key_src, src, src_ok, num, weights=weights)
    if reference_points is None:
        # Dense references: the nearest-neighbour distance between two sparse samples of the
        # same surface is a noise floor that shrinks with the depth scale, which biases the
        # losses toward smaller depths (measured in BENCHMARKS.md); the official code uses
        # every pixel as reference for the same reason of density.
        return p, p_valid, src, src_ok, key_view
    num_ref = min(int(reference_points), height * width)
    s_pts, s_valid = pointcloud.subsample(key_surface, src, src_ok, num_ref, weights=weights)
    return p, p_valid, s_pts, s_valid, key_view


def _solid_angle_weights(height: int, width: int) -> Array:
    # Solid angle of a pixel ∝ cos(latitude): weight by it so the sphere is sampled evenly.
    _, lat = sphere.pixel_lonlat(height, width)
    return jnp.cos(lat).reshape(-1)


def _grid_of(depth: Array, reference_points: Optional[int]):
    # Dense references are whole panoramas (row-major H × W clouds): the kNN then prunes by
    # pixel tiles instead of scoring every pixel (same neighbours; pointcloud.knn's ref_grid),
    # ≈ 9× faster than brute force at 64 × 128 with M = 1024 (BENCHMARKS.md, knn block); below
    # ~4 k pixels brute force is cheaper.
    return depth.shape if reference_points is None and depth.size >= 4096 else None


def _source_normals(p, p_valid, surface, surface_valid, *, num_neighbors, chunk, grid):
    """PCA normals (M, 3) of D̂'s query points in D̂'s frame (zeros where undefined)."""
    return pointcloud.estimate_normals(p, num_neighbors, valid=p_valid, reference=surface,
                                       reference_valid=surface_valid, chunk=chunk, reference_grid=grid)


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
    # By component (see pointcloud._dot3): row-wise n ↦ R⁻¹ n.
    out = normals[:, 0:1] * inverse[:, 0] + normals[:, 1:2] * inverse[:, 1] + normals[:, 2:3] * inverse[:, 2]
    norm_sq = pointcloud._dot3(out, out)
    return out * jnp.where(norm_sq > 0, jax.lax.rsqrt(jnp.where(norm_sq > 0, norm_sq, 1.0)), 0.0)[:, None]


def _view_terms(p, p_valid, source_normals, key_view, depth, view_depth, view_valid, rotation, translation, *,
                num_neighbors, max_sq_dist, chunk, reference_points, scale_invariant, query_weights=None):
    """Chamfer and normal terms of one view from D̂'s shared query points; normal None if no normals.

    ``query_weights`` (M,): weight each query's terms (None: equal weights, what the losses
    do with their solid-angle draw; the bench's full-resolution reference passes cos(latitude)
    with every pixel as a query, the limit the M-point draw tends to).
    """
    _check_depth("view_depth", view_depth, depth.shape)
    _check_mask("view_valid", view_valid, depth.shape)
    _check_pose(rotation, translation)
    height, width = depth.shape
    x = warp.transform_points(p, rotation, translation)  # Rᵀ (p − t)
    x_valid = p_valid
    y = sphere.depth_to_points(view_depth).reshape(-1, 3)
    y_valid = (view_valid & (view_depth > 0)).reshape(-1)
    if reference_points is not None:
        y, y_valid = pointcloud.subsample(key_view, y, y_valid, min(int(reference_points), height * width),
                                          weights=_solid_angle_weights(height, width))
    with_normal = source_normals is not None
    k = num_neighbors if with_normal else 1
    if k > y.shape[0]:
        raise ValueError(f"num_neighbors={k} exceeds the {y.shape[0]} reference points")
    sq, idx = pointcloud.knn(x, y, k, ref_valid=y_valid, chunk=chunk, ref_grid=_grid_of(depth, reference_points))
    nearest = sq[:, 0]
    used = x_valid & (nearest < max_sq_dist)  # inf (no valid y) fails the test too
    weight = jnp.ones_like(nearest) if query_weights is None else query_weights
    cham = _weighted_masked_mean(nearest, used, weight)
    if scale_invariant:
        # r² = mean squared range of both clouds, with gradient: scaling both predictions by s
        # scales the residual noise by s and r by s, so only the (1/s − 1)·t term, set by the
        # view's metric translation, depends on s — no reward for shrinking the scene.
        scale_sq = 0.5 * (_mean_sq_range(depth, depth > 0) + _mean_sq_range(view_depth, view_valid & (view_depth > 0)))
        scale_sq = jnp.maximum(scale_sq, 1e-6)
        cham = cham / scale_sq
    if not with_normal:
        return cham, None
    normals = _transform_normals(source_normals, rotation)
    has_normal = jnp.any(source_normals != 0, axis=-1)
    neighbours = y[jnp.maximum(idx, 0)]  # (M, k, 3); empty slots masked below
    offsets = jnp.where(jnp.isfinite(sq)[..., None], neighbours - x[:, None, :], 0.0)
    # By component: a reduce over the size-3 axis becomes a batched GEMM of 3-vectors on CPU
    # (pointcloud._dot3), several times slower forward and backward.
    plane_dist = jnp.abs(pointcloud._dot3(normals[:, None, :], offsets))
    pairs = (used & has_normal)[:, None] & jnp.isfinite(sq)
    normal = _weighted_masked_mean(plane_dist, pairs, jnp.broadcast_to(weight[:, None], pairs.shape))
    if scale_invariant:
        normal = normal / jnp.sqrt(scale_sq)
    return cham, normal


def _chamfer_normal(key, depth, view_depth, view_valid, rotation, translation, *, valid, num_points,
                    num_neighbors, max_sq_dist, chunk, with_normal, reference_points=None,
                    scale_invariant=False):
    p, p_valid, surface, surface_valid, key_view = _source_clouds(key, depth, valid, num_points, reference_points)
    normals = None
    if with_normal:
        normals = _source_normals(p, p_valid, surface, surface_valid, num_neighbors=num_neighbors, chunk=chunk,
                                  grid=_grid_of(depth, reference_points))
    return _view_terms(p, p_valid, normals, key_view, depth, view_depth, view_valid, rotation, translation,
                       num_neighbors=num_neighbors, max_sq_dist=max_sq_dist, chunk=chunk,
                       reference_points=reference_points, scale_invariant=scale_invariant)


@_geometry_doc
def chamfer_loss(
    key: Array,
    depth: Array,
    view_depth: Array,
    view_valid: Array,
    rotation: Array,
    translation: Array,
    *,
    valid: Optional[Array] = None,
    num_points: int = 4096,
    max_sq_dist: float = 0.5,
    reference_points: Optional[int] = None,
    chunk: int = 1024,
    scale_invariant: bool = False,
) -> Array:
    """Chamfer loss (Eq. 2): ``mean_{x ∈ X'} min_{y ∈ Y} |x − y|²``.

    X = the M subsampled points of D̂ moved into the view camera (``Rᵀ (p − t)``), Y = the
    points of D_warp on the valid mask (all of them by default, see ``reference_points``), X' the valid x whose nearest squared
    distance is below ``max_sq_dist`` (the official code's outlier cut). One direction,
    X → Y, as in the official code, which also multiplies by 2: put that factor in the loss
    weight. Equal to the first output of ``chamfer_normal_loss`` for the same key.

    Args:
      <geometry arguments>

    Returns:
      () scalar (m²).
    """
    cham, _ = _chamfer_normal(key, depth, view_depth, view_valid, rotation, translation, valid=valid,
                              num_points=num_points, num_neighbors=1, max_sq_dist=max_sq_dist, chunk=chunk,
                              with_normal=False, reference_points=reference_points,
                              scale_invariant=scale_invariant)
    return cham


@_geometry_doc
def normal_loss(
    key: Array,
    depth: Array,
    view_depth: Array,
    view_valid: Array,
    rotation: Array,
    translation: Array,
    *,
    valid: Optional[Array] = None,
    num_points: int = 4096,
    num_neighbors: int = 15,
    max_sq_dist: float = 0.5,
    reference_points: Optional[int] = None,
    chunk: int = 1024,
    scale_invariant: bool = False,
) -> Array:
    """Normal loss (Eq. 3): point-to-plane distance ``mean |n_x · (y_j − x)|``.

    For every moved D̂ point x (as in ``chamfer_loss``) with PCA normal n_x (``num_neighbors``
    nearest points of the moved cloud, gradient flows through the normals too) and its
    ``num_neighbors`` nearest D_warp points y_j, averaged over all (x, j) pairs with x in X'
    (nearest squared distance below ``max_sq_dist``), as the official code does with
    K = 15. The official code multiplies by 2: put that factor in the loss weight.

    Args:
      <geometry arguments>
      num_neighbors: k of the normals and of the point-to-plane neighbours.

    Returns:
      () scalar (m).
    """
    return chamfer_normal_loss(key, depth, view_depth, view_valid, rotation, translation, valid=valid,
                               num_points=num_points, num_neighbors=num_neighbors, max_sq_dist=max_sq_dist,
                               chunk=chunk, reference_points=reference_points,
                               scale_invariant=scale_invariant)[1]


@_geometry_doc
def chamfer_normal_loss(
    key: Array,
    depth: Array,
    view_depth: Array,
    view_valid: Array,
    rotation: Array,
    translation: Array,
    *,
    valid: Optional[Array] = None,
    num_points: int = 4096,
    num_neighbors: int = 15,
    max_sq_dist: float = 0.5,
    reference_points: Optional[int] = None,
    chunk: int = 1024,
    scale_invariant: bool = False,
) -> Tuple[Array, Array]:
    """Chamfer (Eq. 2) and normal (Eq. 3) losses sharing one subsampling and one kNN search.

    What the method calls: the same M-point clouds and the same X → Y kNN (k =
    ``num_neighbors``; Chamfer uses the first neighbour) serve both terms; see
    ``chamfer_loss`` and ``normal_loss`` for the equations.

    Args:
      <geometry arguments>
      num_neighbors: k of the normals and of the point-to-plane neighbours.

    Returns:
      ``(chamfer (), normal ())``.
    """
    return _chamfer_normal(key, depth, view_depth, view_valid, rotation, translation, valid=valid,
                           num_points=num_points, num_neighbors=num_neighbors, max_sq_dist=max_sq_dist,
                           chunk=chunk, with_normal=True, reference_points=reference_points,
                           scale_invariant=scale_invariant)


@_geometry_doc
def chamfer_normal_loss_views(
    key: Array,
    depth: Array,
    view_depth: Array,
    view_valid: Array,
    rotation: Array,
    translation: Array,
    *,
    valid: Optional[Array] = None,
    num_points: int = 4096,
    num_neighbors: int = 15,
    max_sq_dist: float = 0.5,
    reference_points: Optional[int] = None,
    chunk: int = 1024,
    scale_invariant: bool = False,
) -> Tuple[Array, Array]:
    """``chamfer_normal_loss`` against N views of one image, with one draw of D̂'s points.

    The M query points of D̂ and their PCA normals are computed once, in D̂'s frame, and
    moved into each view (normals by ``R⁻¹ n``); each view then needs only its own kNN
    search. Per view this is the single-view loss with the same subsampling rule — the
    views just share the draw, as views of one image share D̂ — and it saves N − 1 of the
    N normal searches of a vmap of ``chamfer_normal_loss`` (``BENCHMARKS.md``). For a
    stretch view the normals are the stretched planes' (see ``_transform_normals``).

    Args:
      <geometry arguments>
      num_neighbors: k of the normals and of the point-to-plane neighbours.

    Shapes: ``view_depth``/``view_valid`` (N, H, W), ``rotation`` (N, 3, 3), ``translation``
    (N, 3); ``depth`` (H, W) as in the single-view loss.

    Returns:
      ``(chamfer (N,), normal (N,))``: per view, the () values of ``chamfer_normal_loss``.
    """
    if view_depth.ndim != 3:
        raise ValueError(f"view_depth must be (N, H, W) for N views, got shape {view_depth.shape}")
    n = view_depth.shape[0]
    if view_valid.shape[:1] != (n,) or rotation.shape != (n, 3, 3) or translation.shape != (n, 3):
        raise ValueError(
            f"views disagree: view_depth {view_depth.shape}, view_valid {view_valid.shape}, "
            f"rotation {rotation.shape} (need ({n}, 3, 3)), translation {translation.shape} (need ({n}, 3))"
        )
    p, p_valid, surface, surface_valid, key_view = _source_clouds(key, depth, valid, num_points, reference_points)
    normals = _source_normals(p, p_valid, surface, surface_valid, num_neighbors=num_neighbors, chunk=chunk,
                              grid=_grid_of(depth, reference_points))

    def one(key_v, vd, vv, r, t):
        return _view_terms(p, p_valid, normals, key_v, depth, vd, vv, r, t, num_neighbors=num_neighbors,
                           max_sq_dist=max_sq_dist, chunk=chunk, reference_points=reference_points,
                           scale_invariant=scale_invariant)

    return jax.vmap(one)(jax.random.split(key_view, n), view_depth, view_valid, rotation, translation)


def view_scale_ratio(view_depth: Array, splat_depth: Array, valid: Array) -> Array:
    """Median of ``view_depth / splat_depth`` over ``valid`` pixels, under stop-gradient.

    A synthetic view's image is a resampling of the original (splat, holes filled), and the
    network's prediction on it is not at the scale of the geometry it was rendered from: on
    the embedded benchmark the source network predicts its views 1.4 % farther than the
    warped D̂ in domain and 4–8 % farther on target domains (``BENCHMARKS.md``, "view scale
    bias"). Consistency losses then move the scale of every depth by that bias instead of
    learning shape. Dividing the view's prediction by this ratio before the Chamfer/normal
    losses removes the relative-scale pull (``AdaptConfig.align_view_scale``, a departure
    from the paper). 1 where no pixel is valid.

    Args:
      view_depth: (H, W) the network's prediction on the view.
      splat_depth: (H, W) the range the splat carried into the view (D̂ warped; 0 = none).
      valid: (H, W) bool, pixels where both are known.

    Returns:
      () positive scalar, no gradient.
    """
    _check_depth("view_depth", view_depth)
    _check_depth("splat_depth", splat_depth, view_depth.shape)
    _check_mask("valid", valid, view_depth.shape)
    view_depth, splat_depth = jax.lax.stop_gradient(view_depth), jax.lax.stop_gradient(splat_depth)
    use = valid & (splat_depth > 0) & (view_depth > 0)
    ratio = jnp.where(use, view_depth / jnp.where(use, splat_depth, 1.0), jnp.nan)
    median = jnp.nanmedian(ratio)
    return jnp.where(jnp.any(use), median, 1.0)


# ---------------------------------------------------------------- consistency baselines


def flip_loss(depth: Array, image: Array, predict: Predict) -> Array:
    """Flip consistency (Eq. 4): ``L = ‖D̂ − flip(F(flip(I)))‖₂``.

    ``flip`` is the exact horizontal mirror (u ↦ −u). Both branches are the same network
    and neither is more reliable, so gradients flow through both (no stop-gradient).
    ‖·‖₂: masked RMSE over pixels valid (> 0) in both.

    Args:
      depth: (H, W) prediction D̂ = F(I) (gradient flows).
      image: (H, W, 3) the image I.
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].

    Returns:
      () scalar.
    """
    _check_depth("depth", depth)
    _check_image("image", image, depth.shape)
    mirrored = sphere.flip(_depth_of(predict(sphere.flip(image)), depth.shape, "predict"))
    return masked_rmse(depth, mirrored, (depth > 0) & (mirrored > 0))


def drop_patches(
    key: Array, image: Array, *, grid: Tuple[int, int] = (4, 8), drop_fraction: float = 0.1
) -> Tuple[Array, Array]:
    """Zero a random ``round(drop_fraction · N_h · N_w)`` of the N_h × N_w patches of an image.

    The image is split into ``grid = (N_h, N_w)`` near-equal patches (row y belongs to patch
    row ``⌊y N_h / H⌋``, likewise for columns), and exactly that many distinct patches are
    drawn uniformly.

    Args:
      key: PRNG key.
      image: (H, W, C) image.
      grid: (N_h, N_w) patch grid (static).
      drop_fraction: fraction of patches dropped (static).

    Returns:
      ``(masked image (H, W, C), keep (H, W) bool)``.
    """
    if image.ndim != 3:
        raise ValueError(f"image must be (H, W, C), got shape {image.shape}")
    height, width = image.shape[:2]
    n_h, n_w = grid
    if not (1 <= n_h <= height and 1 <= n_w <= width):
        raise ValueError(f"grid {grid} must have between 1 and (H, W) = {(height, width)} patches per axis")
    if not 0.0 <= drop_fraction <= 1.0:
        raise ValueError(f"drop_fraction must be in [0, 1], got {drop_fraction}")
    num_patches = n_h * n_w
    num_drop = int(round(drop_fraction * num_patches))
    dropped = jnp.zeros((num_patches,), bool)
    if num_drop > 0:
        _, chosen = jax.lax.top_k(jax.random.uniform(key, (num_patches,)), num_drop)
        dropped = dropped.at[chosen].set(True)
    rows = (jnp.arange(height) * n_h) // height
    cols = (jnp.arange(width) * n_w) // width
    keep = ~dropped[rows[:, None] * n_w + cols[None, :]]
    return image * keep[..., None].astype(image.dtype), keep


def mask_loss(
    key: Array,
    depth: Array,
    image: Array,
    predict: Predict,
    *,
    grid: Tuple[int, int] = (4, 8),
    drop_fraction: float = 0.1,
    stop_gradient_target: bool = True,
) -> Array:
    """Mask consistency (Eq. 5): ``L = ‖sg(D̂) − F(M ⊙ I)‖₂``.

    M zeroes a random 10 % of the N_h × N_w = 4 × 8 patches, new at every call (``key``);
    see ``drop_patches``. Stop-gradient on D̂ by default: the unmasked prediction sees more
    of the scene and is the teacher (as in masked-image consistency); letting gradients
    through it would also pull the full-image prediction toward the degraded one.
    ‖·‖₂: masked RMSE over all pixels valid (> 0) in both, masked patches included.

    Args:
      key: PRNG key of the patch mask.
      depth: (H, W) prediction D̂ = F(I).
      image: (H, W, 3) the image I.
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      grid: (N_h, N_w) patch grid.
      drop_fraction: fraction of patches dropped.
      stop_gradient_target: treat D̂ as a constant target.

    Returns:
      () scalar.
    """
    _check_depth("depth", depth)
    _check_image("image", image, depth.shape)
    masked, _ = drop_patches(key, image, grid=grid, drop_fraction=drop_fraction)
    target = jax.lax.stop_gradient(depth) if stop_gradient_target else depth
    pred = _depth_of(predict(masked), depth.shape, "predict")
    return masked_rmse(pred, target, (target > 0) & (pred > 0))


def _box3(x: Array) -> Array:
    """3 × 3 mean filter of (H, W, C), periodic in x, edge-clamped in y."""
    padded = jnp.concatenate([x[:, -1:], x, x[:, :1]], axis=1)  # wrap one column each side
    padded = jnp.concatenate([padded[:1], padded, padded[-1:]], axis=0)  # clamp one row
    total = jax.lax.reduce_window(padded, 0.0, jax.lax.add, (3, 3, 1), (1, 1, 1), "VALID")
    return total / 9.0


def _ssim(a: Array, b: Array) -> Array:
    """Per-pixel SSIM (H, W, C) of two images with 3 × 3 windows (the monodepth form)."""
    c1, c2 = 0.01**2, 0.03**2
    mu_a, mu_b = _box3(a), _box3(b)
    var_a = _box3(a * a) - mu_a**2
    var_b = _box3(b * b) - mu_b**2
    cov = _box3(a * b) - mu_a * mu_b
    # Denominator >= c1 · c2 > 0: no guard needed.
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))


def photometric_loss(
    view_depth: Array,
    image: Array,
    view_image: Array,
    view_valid: Array,
    rotation: Array,
    translation: Array,
    *,
    ssim_weight: float = 0.85,
) -> Array:
    """Photometric consistency (Eq. 6) between a synthetic view and the original image.

    The view (``view_image``, forward-splatted from I at pose (R, t)) gets the network's
    depth ``D_warp = F(view_image)``; every view pixel is lifted with D_warp, moved back to
    the source frame (``R q + t``) and the source image I sampled there
    (``warp.backward_warp``), giving Î. The loss is the masked mean of
    ``α (1 − SSIM(I_v, Î)) / 2 + (1 − α) |I_v − Î|`` (channel mean, 3 × 3 SSIM, α =
    ``ssim_weight``) over pixels valid in the view and with D_warp > 0. The view image and
    I are data (the splat is not differentiated, as in the official code's ``no_grad``);
    the gradient reaches the network through D_warp's sampling coordinates.

    Args:
      view_depth: (H, W) prediction D_warp on the synthetic view (gradient flows).
      image: (H, W, 3) the original image I.
      view_image: (H, W, 3) the synthetic view I_v.
      view_valid: (H, W) boolean mask of the view's valid pixels.
      rotation: (3, 3) R of the view pose (any invertible map, as in ``chamfer_loss``).
      translation: (3,) t of the view pose.
      ssim_weight: α.

    Returns:
      () scalar.
    """
    _check_depth("view_depth", view_depth)
    _check_image("image", image, view_depth.shape)
    _check_image("view_image", view_image, view_depth.shape)
    _check_mask("view_valid", view_valid, view_depth.shape)
    _check_pose(rotation, translation)
    view_image = jax.lax.stop_gradient(view_image)
    recon, recon_valid = warp.backward_warp(jax.lax.stop_gradient(image), view_depth, rotation, translation)
    l1 = jnp.abs(view_image - recon)
    dssim = jnp.clip(0.5 * (1.0 - _ssim(view_image, recon)), 0.0, 1.0)
    error = jnp.mean(ssim_weight * dssim + (1.0 - ssim_weight) * l1, axis=-1)
    return _masked_mean(error, view_valid & recon_valid)


def pseudo_label_loss(depth: Array, image: Array, predict: Predict, *, num_rotations: int = 4) -> Array:
    """Pseudo-labelling with rotation ensembling (Eq. 7): ``L = ‖D̂ − sg(D̄)‖₂``.

    ``D̄ = (1/K) Σ_{j=0}^{K−1} R_j⁻¹(F(R_j(I)))`` with R_j the yaw rotation by 2πj/K
    (``sphere.rotate``; j = 0 is D̂ itself, so K − 1 extra network calls). Stop-gradient on
    D̄: it is a label, and without it the loss could be lowered by degrading the ensemble
    rather than improving D̂. ‖·‖₂: masked RMSE over pixels valid in both.

    Args:
      depth: (H, W) prediction D̂ = F(I) (gradient flows).
      image: (H, W, 3) the image I.
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      num_rotations: K (static, >= 1).

    Returns:
      () scalar.
    """
    _check_depth("depth", depth)
    _check_image("image", image, depth.shape)
    if num_rotations < 1:
        raise ValueError(f"num_rotations must be >= 1, got {num_rotations}")
    total = depth
    if num_rotations > 1:
        yaws = 2.0 * jnp.pi * jnp.arange(1, num_rotations, dtype=jnp.float32) / num_rotations
        rotations = sphere.rotation_matrix(yaws)  # (K-1, 3, 3)
        rotated = jax.vmap(lambda r: sphere.rotate(image, r))(rotations)
        preds = _predict_depths(predict, rotated, "predict")
        back = jax.vmap(lambda d, r: sphere.rotate(d, r.T))(preds, rotations)
        total = total + jnp.sum(back, axis=0)
    target = jax.lax.stop_gradient(total / num_rotations)
    return masked_rmse(depth, target, (depth > 0) & (target > 0))


# ----------------------------------------------------------------------- UDA baselines


def _stylise(style_fn, content, style_image):
    return style.adain(content, style_image) if style_fn is None else style_fn(content, style_image)


def _check_source(source_image: Array, source_depth: Array) -> None:
    _check_depth("source_depth", source_depth)
    _check_image("source_image", source_image, source_depth.shape)


def _edge_aware_smoothness(depth: Array, image: Array) -> Array:
    """Mean ``|∂ d̃| · exp(−|∂ I|)`` in x (periodic) and y, with d̃ = D / mean(D)."""
    valid = depth > 0
    mean = _masked_mean(depth, valid)
    scaled = depth / jnp.where(mean > 0, mean, 1.0)
    dx = scaled - jnp.roll(scaled, -1, axis=1)
    dy = scaled[1:] - scaled[:-1]
    wx = jnp.exp(-jnp.mean(jnp.abs(image - jnp.roll(image, -1, axis=1)), axis=-1))
    wy = jnp.exp(-jnp.mean(jnp.abs(image[1:] - image[:-1]), axis=-1))
    vx = valid & jnp.roll(valid, -1, axis=1)
    vy = valid[1:] & valid[:-1]
    return _masked_mean(jnp.abs(dx) * wx, vx) + _masked_mean(jnp.abs(dy) * wy, vy)




def t2net_loss(
    depth: Array,
    image: Array,
    source_image: Array,
    source_depth: Array,
    predict: Predict,
    *,
    smooth_weight: float = 0.01,
    style_fn: Optional[Callable[[Array, Array], Array]] = None,
) -> Array:
    """T2Net (Eq. 8): translate labelled source images to the target style and supervise.

    ``L = ‖F(F_style(I_s; I_t)) − D_s‖₂ + λ · smooth(D̂, I_t)``, where F_style(I_s; I_t) has
    I_s's content and I_t's statistics, ‖·‖₂ is the masked RMSE on D_s > 0 and ``smooth``
    is T2Net's edge-aware smoothness of the target prediction,
    ``mean |∂(D̂ / mean D̂)| · exp(−|∂ I_t|)`` over x (periodic) and y, λ = ``smooth_weight``.
    T2Net's GAN and reconstruction terms train its translator; F_style here has no
    parameters, so they vanish. No stop-gradient: both terms train the network.

    Args:
      depth: (H, W) prediction D̂ = F(I_t) (gradient flows, smoothness term).
      image: (H, W, 3) target-domain image I_t.
      source_image: (H_s, W_s, 3) source-domain image I_s (labelled).
      source_depth: (H_s, W_s) its ground-truth range D_s (0 = invalid).
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      style_fn: F_style(content, style) -> content-shaped image; ``style.adain`` when None.
      smooth_weight: λ.

    Returns:
      () scalar.
    """
    _check_depth("depth", depth)
    _check_image("image", image, depth.shape)
    _check_source(source_image, source_depth)
    translated = _stylise(style_fn, source_image, image)
    pred_source = _depth_of(predict(translated), source_depth.shape, "predict")
    supervised = masked_rmse(pred_source, source_depth, source_depth > 0)
    return supervised + smooth_weight * _edge_aware_smoothness(depth, image)


def crdoco_loss(
    depth: Array,
    image: Array,
    source_image: Array,
    source_depth: Array,
    predict: Predict,
    *,
    consistency_weight: float = 1.0,
    style_fn: Optional[Callable[[Array, Array], Array]] = None,
) -> Array:
    """CrDoCo (Eq. 9): supervised translated source plus cross-domain output consistency.

    ``L = ‖F(F_style(I_s; I_t)) − D_s‖₂ + λ ‖D̂ − F(F_style(I_t; I_s))‖₂``: the target
    image and its translation to the source style must give the same depth (CrDoCo's
    pixel-wise cross-domain consistency). Both consistency branches get gradients (the
    consistency is symmetric in CrDoCo; neither branch is a label). ‖·‖₂: masked RMSE (on
    D_s > 0, resp. pixels valid in both); λ = ``consistency_weight``. When I_s and I_t have
    the same size the two extra network calls are batched into one.

    Args:
      depth: (H, W) prediction D̂ = F(I_t) (gradient flows).
      image: (H, W, 3) target-domain image I_t.
      source_image: (H_s, W_s, 3) source-domain image I_s (labelled).
      source_depth: (H_s, W_s) its ground-truth range D_s (0 = invalid).
      predict: the network, (H, W, 3) -> (H, W) [or (depth, features)].
      style_fn: F_style(content, style) -> content-shaped image; ``style.adain`` when None.
      consistency_weight: λ.

    Returns:
      () scalar.
    """
    _check_depth("depth", depth)
    _check_image("image", image, depth.shape)
    _check_source(source_image, source_depth)
    to_target = _stylise(style_fn, source_image, image)
    to_source = _stylise(style_fn, image, source_image)
    if to_target.shape == to_source.shape:
        preds = _predict_depths(predict, jnp.stack([to_target, to_source]), "predict")
        pred_source, pred_target = preds[0], preds[1]
    else:
        pred_source = _depth_of(predict(to_target), source_depth.shape, "predict")
        pred_target = _depth_of(predict(to_source), depth.shape, "predict")
    supervised = masked_rmse(pred_source, source_depth, source_depth > 0)
    consistency = masked_rmse(depth, pred_target, (depth > 0) & (pred_target > 0))
    return supervised + consistency_weight * consistency


def _check_pair(output) -> None:
    if not (isinstance(output, (tuple, list)) and len(output) == 2):
        raise TypeError("feature_consistency_loss needs predict to return a (depth, features) pair")


def feature_consistency_loss(
    features: Array,
    image: Array,
    source_image: Array,
    source_depth: Array,
    predict: Predict,
    *,
    consistency_weight: float = 1.0,
    style_fn: Optional[Callable[[Array, Array], Array]] = None,
) -> Array:
    """Feature consistency (Eq. 10): supervised translated source plus feature agreement.

    ``L = ‖F(F_style(I_s; I_t)) − D_s‖₂ + λ · mean (φ(I_t) − φ(F_style(I_t; I_s)))²`` with φ
    the network's features: the representation of a target image should not change when
    its style is moved to the source domain (domain-invariant features). The feature
    term is a plain mean squared difference over all positions and channels. No
    stop-gradient: both feature maps come from the trained network and neither is a
    label. ``predict`` must return ``(depth, features)`` here.

    Args:
      features: (h, w, C) features φ(I_t) of the network on the target image (gradient flows).
      image: (H, W, 3) target-domain image I_t.
      source_image: (H_s, W_s, 3) source-domain image I_s (labelled).
      source_depth: (H_s, W_s) its ground-truth range D_s (0 = invalid).
      predict: the network, (H, W, 3) -> (depth (H, W), features (h, w, C)).
      style_fn: F_style(content, style) -> content-shaped image; ``style.adain`` when None.
      consistency_weight: λ.

    Returns:
      () scalar.
    """
    _check_image("image", image)
    _check_source(source_image, source_depth)
    to_target = _stylise(style_fn, source_image, image)
    to_source = _stylise(style_fn, image, source_image)
    if to_target.shape == to_source.shape:
        # One batched network call for both translated images.
        stacked = jax.vmap(predict)(jnp.stack([to_target, to_source]))
        _check_pair(stacked)
        pred_source, translated_features = stacked[0][0], stacked[1][1]
    else:
        out_source, out_target = predict(to_target), predict(to_source)
        _check_pair(out_source)
        _check_pair(out_target)
        pred_source, translated_features = out_source[0], out_target[1]
    if pred_source.shape != source_depth.shape:
        raise ValueError(f"predict returned depth of shape {pred_source.shape}, expected {source_depth.shape}")
    if translated_features.shape != features.shape:
        raise ValueError(
            f"features have shape {features.shape} but predict returned features of shape {translated_features.shape}"
        )
    supervised = masked_rmse(pred_source, source_depth, source_depth > 0)
    diff = features - translated_features
    return supervised + consistency_weight * jnp.mean(diff * diff)


def gt_loss(depth: Array, gt_depth: Array) -> Array:
    """Ground-truth training, the oracle (Eq. 11): ``L = ‖D̂ − D_gt‖₂`` on D_gt > 0.

    Args:
      depth: (H, W) prediction D̂ (gradient flows).
      gt_depth: (H, W) ground-truth range; 0 = no measurement.

    Returns:
      () scalar.
    """
    _check_depth("depth", depth)
    _check_depth("gt_depth", gt_depth, depth.shape)
    return masked_rmse(depth, gt_depth, gt_depth > 0)
