"""Point clouds with masks: weighted subsampling, Chamfer, PCA normals.

Clouds are fixed-shape (N, 3) arrays with an (N,) boolean validity mask instead of ragged
arrays, so everything jit-compiles once per shape and batches with ``jax.vmap``. Every
function here is unbatched; neighbour searches go through ``pcal_jax.knn.knn``.
"""

from __future__ import annotations

from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import validate
from pcal_jax.knn import check_cloud, check_cloud_values, check_mask, dot3, knn

Array = jax.Array

__all__ = ["subsample", "chamfer", "estimate_normals", "smallest_eigenvector"]


def _matvec3(m: Array, x: Array) -> Array:
    """``m @ x`` for a (3, 3) matrix and a (3,) vector, by component (see ``dot3``)."""
    return m[:, 0] * x[0] + m[:, 1] * x[1] + m[:, 2] * x[2]

def subsample(
    key: Array,
    points: Array,
    valid: Array,
    num: int,
    *,
    weights: Optional[Array] = None,
    replace: bool = False,
) -> Tuple[Array, Array]:
    """Draw ``num`` points of a masked cloud, with probability proportional to ``weights``.

    Without replacement (default) this is successive weighted sampling, done in one shot
    with the Gumbel-top-k trick: each valid point gets the score ``log w + Gumbel`` and the
    ``num`` largest scores win. With ``replace=True`` the draws are independent
    (inverse-CDF) samples, exactly ∝ w, duplicates possible. For a panorama pass ``cos(latitude)`` as
    the weights so the sphere is sampled evenly (pixels near the poles cover less solid
    angle). Points with weight 0 or ``valid`` False are never drawn; when fewer than
    ``num`` can be drawn without replacement the extra slots come back flagged invalid.

    Args:
      key: PRNG key.
      points: (N, 3) cloud (gradients flow to the drawn points).
      valid: (N,) boolean mask.
      num: number of points to draw (static); ``num <= N`` without replacement.
      weights: (N,) non-negative sampling weights; uniform when None.
      replace: draw with replacement.

    Returns:
      ``(points (num, 3), valid (num,))``.

    Checked always: shapes and dtypes, ``num`` an integer >= 1 (<= N without replacement),
    ``replace`` a bool. Eagerly only: ``weights`` finite and >= 0.
    """
    check_cloud("points", points)
    n = points.shape[0]
    valid = check_mask("valid", valid, n)
    validate.number("subsample: num", num, integer=True, positive=True)
    validate.flag("subsample: replace", replace)
    if not replace and num > n:
        raise ValueError(f"cannot draw num={num} points without replacement from a cloud of {n} points")
    if weights is None:
        weights = jnp.ones((n,), points.dtype)
    elif jnp.shape(weights) != (n,):
        raise ValueError(f"weights must have shape ({n},) to match the cloud, got shape {jnp.shape(weights)}")
    elif not isinstance(weights, jax.core.Tracer):
        w = np.asarray(weights, dtype=np.float64)
        if not (np.isfinite(w) & (w >= 0)).all():
            raise ValueError(f"subsample: weights must be finite and >= 0, got {int(np.isnan(w).sum())} NaN, "
                             f"{int((w < 0).sum())} negative, {int(np.isinf(w).sum())} inf of {n}")
    usable = valid & (weights > 0)
    if replace:
        # Inverse-CDF sampling, O(N + num log N): ``jax.random.categorical`` with a sample
        # shape materialises a (num, N) Gumbel matrix (≈ 1000× slower at N = 8 k, num = 1 k).
        # Zero-weight points have empty CDF intervals, so searchsorted never lands on them.
        mass = jax.lax.stop_gradient(jnp.where(usable, weights, 0.0))
        cdf = jnp.cumsum(mass)
        u = jax.random.uniform(key, (num,), dtype=cdf.dtype) * cdf[-1]
        idx = jnp.minimum(jnp.searchsorted(cdf, u, side="right"), n - 1)
        drawn = usable[idx]
    else:
        # log of a guarded argument: log(0) = -inf would give a NaN gradient (weights are
        # data, not trained, but keep the graph clean anyway).
        logits = jnp.where(usable, jnp.log(jnp.where(usable, weights, 1.0)), -jnp.inf)
        logits = jax.lax.stop_gradient(logits)
        scores = logits + jax.random.gumbel(key, (n,), dtype=logits.dtype)
        top, idx = jax.lax.top_k(scores, num)
        drawn = jnp.isfinite(top)
    return points[idx], drawn

def _masked_mean(values: Array, mask: Array) -> Array:
    """Mean of ``values`` where ``mask``; 0 when nothing is selected (values there may be inf)."""
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1).astype(total.dtype)


def _one_way(x: Array, y: Array, x_valid: Array, y_valid: Array, max_sq_dist: Optional[float], chunk: int) -> Array:
    sq, _ = knn(x, y, 1, ref_valid=y_valid, chunk=chunk)
    sq = sq[:, 0]
    use = x_valid & jnp.isfinite(sq)
    if max_sq_dist is not None:
        use = use & (sq < max_sq_dist)
    return _masked_mean(sq, use)


def chamfer(
    x: Array,
    y: Array,
    *,
    x_valid: Optional[Array] = None,
    y_valid: Optional[Array] = None,
    max_sq_dist: Optional[float] = 0.5,
    symmetric: bool = False,
    chunk: int = 1024,
) -> Array:
    """Chamfer distance on squared nearest-neighbour distances, with the official outlier cut.

    ``mean_{x ∈ X'} min_{y ∈ Y} |x − y|²`` where X' are the valid x whose nearest valid y
    is closer than ``max_sq_dist`` (strictly, as the official code's
    ``dists[dists < 0.5].mean()``); 0 when X' is empty. ``symmetric=True`` adds the same
    term from y to x. ``max_sq_dist=None`` disables the cut.

    Args:
      x: (N, 3) cloud; y: (M, 3) cloud.
      x_valid: (N,) boolean mask; y_valid: (M,) boolean mask (all valid when None).
      max_sq_dist: threshold on squared distance (m²).
      symmetric: add the y → x direction.
      chunk: kNN query chunk size.

    Returns:
      () scalar.

    Checked always: shapes and dtypes (one cloud each: vmap for batches), ``max_sq_dist`` a
    number > 0 (inf allowed) or None (when it is not traced), ``symmetric`` a bool, ``chunk`` a positive integer.
    Eagerly only: the valid points of both clouds are finite. Under jit a NaN point is not
    caught: its distance fails the ``< max_sq_dist`` cut and it drops out of the mean (with
    ``max_sq_dist=None`` the result is NaN).
    """
    check_cloud("x", x)
    check_cloud("y", y)
    x_valid = check_mask("x_valid", x_valid, x.shape[0])
    y_valid = check_mask("y_valid", y_valid, y.shape[0])
    if max_sq_dist is not None and not isinstance(max_sq_dist, jax.core.Tracer):  # a traced cut is not checked
        scalar = np.asarray(max_sq_dist).item() if jnp.ndim(max_sq_dist) == 0 else max_sq_dist
        validate.number("chamfer: max_sq_dist", scalar, positive=True, finite=False)
    validate.flag("chamfer: symmetric", symmetric)
    check_cloud_values("x", x, x_valid)
    check_cloud_values("y", y, y_valid)
    out = _one_way(x, y, x_valid, y_valid, max_sq_dist, chunk)
    if symmetric:
        out = out + _one_way(y, x, y_valid, x_valid, max_sq_dist, chunk)
    return out


def smallest_eigenvector(cov: Array) -> Array:
    """Unit eigenvector (3,) of the smallest eigenvalue of a symmetric (3, 3) matrix.

    A stack (..., 3, 3) is vmapped: (..., 3). Checked always: the shape (..., 3, 3) and a
    floating dtype; eagerly only: finite and symmetric (within 1e-5 of its scale) — eigh
    reads one triangle, so a non-symmetric matrix would give a silently wrong vector.
    The NaN-safe derivative is ``_smallest_eigenvector``'s (its docstring says how).
    """
    shape = tuple(jnp.shape(cov))
    if len(shape) < 2 or shape[-2:] != (3, 3):
        raise ValueError(f"smallest_eigenvector: cov must be a (3, 3) matrix or a stack (..., 3, 3), got shape {shape}")
    if not jnp.issubdtype(jnp.result_type(cov), jnp.floating):
        raise TypeError(f"smallest_eigenvector: cov must be floating point, got dtype {jnp.result_type(cov)}")
    if not isinstance(cov, jax.core.Tracer):
        m = np.asarray(cov, dtype=np.float64)
        if not np.isfinite(m).all():
            raise ValueError("smallest_eigenvector: cov must be finite")
        asym = float(np.abs(m - np.swapaxes(m, -1, -2)).max())
        if asym > 1e-5 * max(float(np.abs(m).max()), 1e-30):
            raise ValueError(f"smallest_eigenvector: cov must be symmetric, got max |C - Cᵀ| = {asym:.3g}")
    if len(shape) > 2:
        return jax.vmap(smallest_eigenvector)(cov)
    return _smallest_eigenvector(cov)


@jax.custom_jvp
def _smallest_eigenvector(cov: Array) -> Array:
    """``smallest_eigenvector`` of one (3, 3) matrix (unchecked).

    The value comes from ``jnp.linalg.eigh``. Its derivative is a custom JVP: JAX's eigh
    derivative builds the full ``1 / (λ_j − λ_i)`` matrix, which is inf whenever the two
    *larger* eigenvalues coincide (an isotropic planar patch, a regular grid) and then
    turns into NaN (0 · inf) in reverse mode even though the smallest eigenvector is
    perfectly well defined there. We use only the gaps to the smallest eigenvalue,
    ``dv₀ = Σ_{j>0} v_j (v_jᵀ dC v₀) / (λ₀ − λ_j)``, and drop terms whose gap vanishes
    (a degenerate normal: collinear or coincident points), where the normal is undefined.
    """
    return jnp.linalg.eigh(cov)[1][:, 0]


@_smallest_eigenvector.defjvp
def _smallest_eigenvector_jvp(primals, tangents):
    (cov,), (dcov,) = primals, tangents
    w, v = jnp.linalg.eigh(cov)
    return v[:, 0], _eigenvector_derivative(w, v, dcov)


def _cross_null_vector(m: Array) -> Tuple[Array, Array]:
    """Unit vector spanning the null space of a rank-2 (3, 3) matrix, and its squared size.

    The null space is orthogonal to every row, so it is the largest of the three pairwise
    cross products of the rows (the best conditioned one). Returns ``(unit (3,), |c|² ())``;
    the vector is arbitrary (e_x) when all products vanish.
    """
    crosses = jnp.stack([jnp.cross(m[0], m[1]), jnp.cross(m[0], m[2]), jnp.cross(m[1], m[2])])
    size = dot3(crosses, crosses)
    best = crosses[jnp.argmax(size)]
    best_size = jnp.max(size)
    ok = best_size > 0
    # Guarded division: a zero vector must not give 0/0 (or a NaN gradient) in the other branch.
    unit = jnp.where(ok, best / jnp.sqrt(jnp.where(ok, best_size, 1.0)), jnp.array([1.0, 0.0, 0.0], m.dtype))
    return unit, best_size


def _orthonormal_complement(u: Array) -> Tuple[Array, Array]:
    """Two unit vectors (3,) completing the unit vector u (3,) to an orthonormal basis."""
    # Cross with the axis least aligned with u: never near-parallel, so no tiny norm.
    axis = jnp.eye(3, dtype=u.dtype)[jnp.argmin(jnp.abs(u))]
    e1 = jnp.cross(u, axis)
    e1 = e1 / jnp.sqrt(jnp.sum(e1 * e1))  # |e1| >= sqrt(2/3) since |u_min| <= 1/sqrt(3)
    return e1, jnp.cross(u, e1)


def _eigh_3x3(cov: Array) -> Tuple[Array, Array]:
    """Closed-form eigen-decomposition of a symmetric (3, 3) matrix: ``(w (3,), v (3, 3))``.

    Eigenvalues ascending, eigenvectors in the columns, as ``jnp.linalg.eigh`` returns them
    (signs arbitrary). Why not ``eigh``: on CPU XLA runs one LAPACK call per matrix, ≈ 6 µs
    each — 40 k normals cost ≈ 0.25 s per adaptation step at the default preset, more than
    all the other point-cloud work; this form is a few dozen fused vector operations.

    Robust form (the well-separated eigenvalue first, as in D. Eberly's "A Robust
    Eigensolver for 3 × 3 Symmetric Matrices"): the trigonometric formula gives the three
    eigenvalues; the one farthest from the middle one is simple and well conditioned, so its
    eigenvector is the null vector of ``A − λ I`` (cross products of rows, see
    ``_cross_null_vector``); the other two come from the exact 2 × 2 symmetric problem
    (one Jacobi rotation) in the plane orthogonal to it, which stays accurate when they are
    close or equal — where a per-eigenvalue cross product would lose half the digits.
    The matrix is scaled by its trace first (covariances of a few centimetres are ~1e-4).
    """
    cov = 0.5 * (cov + cov.T)
    trace = jnp.trace(cov)
    scale = jnp.where(trace > 0, trace, jnp.maximum(jnp.max(jnp.abs(cov)), 1e-30))
    a = cov / scale
    q = jnp.trace(a) / 3.0
    off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
    b = a - q * jnp.eye(3, dtype=a.dtype)
    p2 = b[0, 0] ** 2 + b[1, 1] ** 2 + b[2, 2] ** 2 + 2.0 * off
    spread = p2 > 1e-14  # else a ≈ q·I: every direction is an eigenvector
    p = jnp.sqrt(jnp.where(spread, p2, 6.0) / 6.0)
    bn = b / p
    # det by cofactors: jnp.linalg.det is an LU factorisation (a LAPACK call per matrix on CPU).
    det = (bn[0, 0] * (bn[1, 1] * bn[2, 2] - bn[1, 2] * bn[2, 1])
           - bn[0, 1] * (bn[1, 0] * bn[2, 2] - bn[1, 2] * bn[2, 0])
           + bn[0, 2] * (bn[1, 0] * bn[2, 1] - bn[1, 1] * bn[2, 0]))
    half_det = jnp.clip(det / 2.0, -1.0, 1.0)
    phi = jnp.arccos(half_det) / 3.0
    lam_max = q + 2.0 * p * jnp.cos(phi)
    lam_min = q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    # half_det >= 0: λ_max is the isolated one (λ_min, λ_mid may be close); else λ_min is.
    max_first = half_det >= 0
    lam_first = jnp.where(max_first, lam_max, lam_min)
    u, _ = _cross_null_vector(a - lam_first * jnp.eye(3, dtype=a.dtype))
    u = jnp.where(spread, u, jnp.array([0.0, 0.0, 1.0], a.dtype))
    e1, e2 = _orthonormal_complement(u)
    a_e1, a_e2 = _matvec3(a, e1), _matvec3(a, e2)
    t00, t01, t11 = dot3(e1, a_e1), dot3(e1, a_e2), dot3(e2, a_e2)
    theta = 0.5 * jnp.arctan2(2.0 * t01, t00 - t11)  # diagonalises [[t00, t01], [t01, t11]]
    c, s = jnp.cos(theta), jnp.sin(theta)
    w_a, w_b = c * e1 + s * e2, c * e2 - s * e1
    mu_a, mu_b = dot3(w_a, _matvec3(a, w_a)), dot3(w_b, _matvec3(a, w_b))
    low, high = jnp.where(mu_a <= mu_b, 1.0, 0.0), jnp.where(mu_a <= mu_b, 0.0, 1.0)
    w_low, w_high = low * w_a + high * w_b, high * w_a + low * w_b
    v = jnp.where(max_first, jnp.stack([w_low, w_high, u], axis=1), jnp.stack([u, w_low, w_high], axis=1))
    # Rayleigh quotients of the unscaled matrix: exact eigenvalues of the returned vectors.
    w = jnp.stack([dot3(v[:, j], _matvec3(cov, v[:, j])) for j in range(3)])
    return w, v


@jax.custom_jvp
def _smallest_eigenvector_3x3(cov: Array) -> Array:
    """``smallest_eigenvector`` with the closed-form ``_eigh_3x3``: same value (up to sign
    and rounding) and the same guarded derivative, without a LAPACK call per matrix."""
    return _eigh_3x3(cov)[1][:, 0]


@_smallest_eigenvector_3x3.defjvp
def _smallest_eigenvector_3x3_jvp(primals, tangents):
    (cov,), (dcov,) = primals, tangents
    w, v = _eigh_3x3(cov)
    return v[:, 0], _eigenvector_derivative(w, v, dcov)


def _eigenvector_derivative(w: Array, v: Array, dcov: Array) -> Array:
    """dv₀ = Σ_{j>0} v_j (v_jᵀ dC v₀) / (λ₀ − λ_j), dropping vanishing gaps (see smallest_eigenvector)."""
    v0 = v[:, 0]
    dsym = 0.5 * (dcov + dcov.T)
    gaps = w[1:] - w[0]  # >= 0
    # A gap below float noise of the spectrum's scale is a degeneracy: no defined direction.
    ok = gaps > 1e-6 * (jnp.abs(w).sum() + 1e-30)
    d_v0 = _matvec3(dsym, v0)
    coef = jnp.stack([dot3(v[:, 1], d_v0), dot3(v[:, 2], d_v0)]) / jnp.where(ok, -gaps, 1.0)
    coef = jnp.where(ok, coef, 0.0)
    return v[:, 1] * coef[0] + v[:, 2] * coef[1]


def estimate_normals(
    points: Array,
    k: int = 15,
    *,
    valid: Optional[Array] = None,
    reference: Optional[Array] = None,
    reference_valid: Optional[Array] = None,
    chunk: int = 1024,
    reference_grid: Optional[Tuple[int, int]] = None,
) -> Array:
    """PCA normals: smallest-eigenvalue eigenvector of each point's k-neighbourhood covariance.

    The neighbourhood is the point's k nearest valid points (itself included) — or, with
    ``reference``, its k nearest valid points of that (typically denser) cloud, which is
    how normals of a subsampled cloud are taken from the full-resolution surface. Its
    covariance is taken about their centroid, and the normal is oriented toward the camera
    (the origin): ``n · p <= 0``. Differentiable w.r.t. the points (see
    ``smallest_eigenvector`` for the NaN-safe derivative, which the closed-form solver used
    here shares). Invalid points, and points with
    fewer than 3 valid neighbours, get the zero vector.

    Args:
      points: (N, 3) cloud in the camera frame.
      k: neighbourhood size (static, 3 <= k <= N).
      valid: (N,) boolean mask; all valid when None.
      reference: optional (R, 3) cloud the neighbourhoods are taken from (default: ``points``).
      reference_valid: (R,) boolean mask of ``reference``; all valid when None.
      chunk: kNN query chunk size.
      reference_grid: ``(H, W)`` when the reference cloud (``reference``, or ``points``) is
        a row-major H × W grid: a faster exact search, see ``knn``'s ``ref_grid``.

    Returns:
      (N, 3) unit normals (zeros where undefined).

    Checked always: shapes and dtypes, ``k`` an integer in [3, R]; eagerly only: the valid
    points (and valid reference points) are finite.
    """
    check_cloud("points", points)
    n = points.shape[0]
    valid = check_mask("valid", valid, n)
    if reference is None:
        reference, reference_valid = points, valid
    else:
        check_cloud("reference", reference)
        reference_valid = check_mask("reference_valid", reference_valid, reference.shape[0])
    validate.number("estimate_normals: k", k, integer=True, positive=True)
    if k < 3:
        raise ValueError(f"k must be at least 3 to define a plane, got {k}")
    check_cloud_values("points", points, valid)
    if reference is not points:
        check_cloud_values("reference", reference, reference_valid)
    sq, idx = knn(points, reference, k, ref_valid=reference_valid, chunk=chunk, ref_grid=reference_grid)
    found = jnp.isfinite(sq)[..., None]  # (N, k, 1)
    count = jnp.sum(found, axis=1)  # (N, 1)
    neighbours = jnp.where(found, reference[jnp.maximum(idx, 0)], 0.0)  # (N, k, 3)
    centroid = jnp.sum(neighbours, axis=1) / jnp.maximum(count, 1)
    centred = jnp.where(found, neighbours - centroid[:, None, :], 0.0)
    # (N, 3, 3) by component (``knn.dot3``: an einsum here is a batched GEMM of 3 × k matrices).
    cov = jnp.stack([jnp.stack([jnp.sum(centred[..., i] * centred[..., j], axis=1) for j in range(3)], -1)
                     for i in range(3)], -2) / jnp.maximum(count, 1)[..., None]
    defined = valid & (count[:, 0] >= 3)
    # Undefined points may have a zero or rank-1 covariance; the guarded derivative keeps
    # that finite, and their output is replaced by 0 below. Closed form, not LAPACK's eigh:
    # same normals, ≈ 25× faster on CPU (``_eigh_3x3``).
    normals = jax.vmap(_smallest_eigenvector_3x3)(cov)
    facing_away = dot3(normals, points)[:, None] > 0
    normals = jnp.where(facing_away, -normals, normals)
    return jnp.where(defined[:, None], normals, 0.0)
