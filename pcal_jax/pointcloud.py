"""Point clouds with masks: weighted subsampling, KD-free kNN, Chamfer, PCA normals.

Clouds are fixed-shape (N, 3) arrays with an (N,) boolean validity mask instead of ragged
arrays, so everything jit-compiles once per shape and batches with ``jax.vmap``. Every
function here is unbatched.

Why brute force: a KD-tree does not jit or differentiate, and on this CPU a chunked
``|x|² + |y|² − 2 x·y`` matrix followed by ``lax.top_k`` is fast enough for the M ≈ 1–4 k
points the losses use (DESIGN.md §8; ``python -m experiments.bench`` measures it).
Selection uses that expansion (cheap, one matmul),
but the distances returned are recomputed exactly as ``Σ (x − y)²`` of the selected pairs:
the expansion cancels catastrophically for nearby points far from the origin, and the
recomputed form has a clean gradient (0, not NaN, at coincident points — we never take
the norm of a difference).
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import native

Array = jax.Array

__all__ = ["subsample", "knn", "chamfer", "estimate_normals", "smallest_eigenvector"]


def _check_cloud(name: str, points: Array) -> None:
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"{name} must be a point cloud of shape (N, 3), got shape {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        raise TypeError(f"{name} must be floating point, got dtype {points.dtype}")


def _check_mask(name: str, mask: Optional[Array], size: int) -> Array:
    if mask is None:
        return jnp.ones((size,), dtype=bool)
    if mask.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},) to match its cloud, got shape {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"{name} must be a boolean mask, got dtype {mask.dtype}")
    return mask


def _dot3(a: Array, b: Array) -> Array:
    """``Σ_i a[..., i] b[..., i]`` over a last axis of size 3, written out by component.

    ``jnp.sum(a * b, -1)``, ``einsum`` and ``@`` on such tiny axes become batched dots that
    XLA's CPU backend hands to a GEMM library (YNNPACK) one 3-vector at a time; the written-out
    form fuses into plain loops: 3-7× faster forward and backward at the losses' shapes.
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _matvec3(m: Array, x: Array) -> Array:
    """``m @ x`` for a (3, 3) matrix and a (3,) vector, by component (see ``_dot3``)."""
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
    """
    _check_cloud("points", points)
    n = points.shape[0]
    valid = _check_mask("valid", valid, n)
    if not replace and num > n:
        raise ValueError(f"cannot draw num={num} points without replacement from a cloud of {n} points")
    if num < 1:
        raise ValueError(f"num must be positive, got {num}")
    if weights is None:
        weights = jnp.ones((n,), points.dtype)
    elif weights.shape != (n,):
        raise ValueError(f"weights must have shape ({n},) to match the cloud, got shape {weights.shape}")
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


# Score given to invalid references: finite (an inf inside a matmul can meet a 0 of the
# kernel's padding and turn into NaN) and far below any real score.
_INVALID_SCORE = -1e30


def _select_neighbours(query: Array, ref: Array, ref_valid: Array, k: int, chunk: int) -> Array:
    """Indices (Q, k) of the k nearest valid references of each query (selection only, no gradient).

    Ranks by the score ``2 q·r − |r|²`` = ``|q|² − |q − r|²``: ``|q|²`` is constant along a
    query's row, so it is dropped, and the score is one matmul of augmented points
    ``[q, 1] · [2r, −|r|²]`` (K = 4) that XLA emits as a single GEMM — about half the time of
    the expanded ``|q|² + |r|² − 2 q·r`` with its separate broadcasts (measured by
    ``experiments.bench``). Invalid references get the row ``[0, 0, 0, −1e30]``, so garbage
    coordinates there cannot leak into the ranking either.
    """
    query = jax.lax.stop_gradient(query)
    ref = jax.lax.stop_gradient(ref)
    ref_aug = jnp.concatenate([2.0 * ref, -jnp.sum(ref * ref, axis=-1, keepdims=True)], axis=-1)
    invalid_row = jnp.array([0.0, 0.0, 0.0, _INVALID_SCORE], ref_aug.dtype)
    ref_aug = jnp.where(ref_valid[:, None], ref_aug, invalid_row)

    def block(q: Array) -> Array:  # (C, 3) -> (C, k)
        q_aug = jnp.concatenate([q, jnp.ones_like(q[:, :1])], axis=-1)
        return jax.lax.top_k(q_aug @ ref_aug.T, k)[1]

    num_query = query.shape[0]
    if num_query <= chunk:
        return block(query)
    # Pad the queries to whole chunks and map over them sequentially: memory O(chunk × N).
    num_chunks = -(-num_query // chunk)
    padded = jnp.concatenate([query, jnp.zeros((num_chunks * chunk - num_query, 3), query.dtype)])
    idx = jax.lax.map(block, padded.reshape(num_chunks, chunk, 3))
    return idx.reshape(num_chunks * chunk, k)[:num_query]


# Grid references: tiles opened in the first round, tiles per later round, and the share of a
# block's queries served per pass of the (rare) later rounds.
_FIRST_TILES = 4
_TILES_PER_ROUND = 4
_STRAGGLER_SHARE = 0.125
# A search ends when the next bound is not below the k-th distance times this: keeps float
# rounding of a bound from ending a search early.
_GRID_MARGIN = 1.0 + 1e-5


def _tile_edge(height: int, width: int) -> int:
    """Tile edge (pixels) for an H × W grid: 8, or larger (a power of two) so that there are
    at most ≈ 512 tiles — 8 at 64×128 and 128×256, 16 at 256×512 (each query scores every
    tile's bound, so the tile count sets the fixed cost per query, the tile size the cost of
    a round)."""
    edge = 8
    while height * width // (edge * edge) > 512:
        edge *= 2
    return edge


def _tile_shape(height: int, width: int) -> Tuple[int, int]:
    """Tile (rows, columns) for an H × W grid: ``_tile_edge`` squared, or the largest
    power-of-two divisor of H resp. W below it."""
    edge = _tile_edge(height, width)
    th = next(t for t in (edge, 16, 8, 4, 2, 1) if t <= edge and height % t == 0)
    tw = next(t for t in (edge, 16, 8, 4, 2, 1) if t <= edge and width % t == 0)
    return th, tw


def _grid_tiles(height: int, width: int) -> np.ndarray:
    """Flat row-major indices (G, P) of the tiles (``_tile_shape``) of an H × W grid."""
    th, tw = _tile_shape(height, width)
    rows = np.arange(height).reshape(height // th, th)
    cols = np.arange(width).reshape(width // tw, tw)
    flat = rows[:, None, :, None] * width + cols[None, :, None, :]  # (H/th, W/tw, th, tw)
    return flat.reshape(-1, th * tw).astype(np.int32)


def _select_neighbours_grid(query: Array, ref: Array, ref_valid: Array, k: int, grid: Tuple[int, int],
                            chunk: int) -> Tuple[Array, Array]:
    """Exact k nearest valid references of a *grid* cloud (an H × W panorama's points, row major).

    Neighbouring pixels are neighbouring points (away from depth edges), so the grid is cut
    into square tiles (``_tile_edge``) with a bounding box each; the squared distance from a
    query to a box is a lower bound for every point in it. Each query opens its 4 tiles of
    smallest bound (one ``top_k`` of 5 over the bounds) and keeps the k nearest of their
    points; when the 5th bound is not below its k-th distance no point left can be nearer,
    so the result is the brute-force one (ties aside), without ever forming the Q × N score
    matrix. On panoramas that ends the search for ≈ 92 % of the queries (64×128 views); the
    others — near the poles, at depth edges — are gathered into a compact batch
    (``_STRAGGLER_SHARE`` of the block at a time) that opens 4 more tiles per round until the
    same test passes, so they do not make every query run another round. Candidate
    distances are the exact ``Σ (q − r)²`` (more accurate than the brute force's expansion,
    which cancels at long range).

    Why it is fast on CPU: XLA's ``TopK`` costs per replacement of its running k best, so
    candidates come tile by tile in order of bound (nearest tile first) and the tile points
    are gathered from a tile-major copy of the cloud (contiguous slices, not one index per
    point). ≈ 2.5× faster than the previous ordered-rounds search at 64×128, ≈ 4× at 256×512
    (``python -m experiments.bench --sections knn``).

    On CPU the same search runs as a native custom call when it is built
    (``pcal_jax.native``: one query at a time, ≈ 7× faster than these XLA ops, the same
    neighbours); this function is then the version for other platforms.

    Returns ``(idx (Q, k), found (Q, k) bool)``; ``found`` is False for empty slots.
    """
    query = jax.lax.stop_gradient(query)
    ref = jax.lax.stop_gradient(ref)
    if k <= native.MAX_K and native.enabled():
        def on_cpu(query, ref, ref_valid):
            return native.grid_knn(query, ref, ref_valid, k, grid, _tile_shape(*grid), _GRID_MARGIN)

        def elsewhere(query, ref, ref_valid):
            return _select_neighbours_grid_xla(query, ref, ref_valid, k, grid, chunk)

        return jax.lax.platform_dependent(query, ref, ref_valid, cpu=on_cpu, default=elsewhere)
    return _select_neighbours_grid_xla(query, ref, ref_valid, k, grid, chunk)


def _select_neighbours_grid_xla(query: Array, ref: Array, ref_valid: Array, k: int, grid: Tuple[int, int],
                                chunk: int) -> Tuple[Array, Array]:
    """``_select_neighbours_grid`` in XLA ops (any platform)."""
    tiles = jnp.asarray(_grid_tiles(*grid))  # (G, P)
    num_tiles, per_tile = tiles.shape
    ref_t = ref[tiles]  # (G, P, 3): tile-major copy, so a tile gathers as one contiguous slice
    ok_t = ref_valid[tiles]
    # Boxes of the valid points; a tile without any gets lo = +inf, hi = -inf: bound +inf.
    lo = jnp.min(jnp.where(ok_t[..., None], ref_t, jnp.inf), axis=1).T  # (3, G)
    hi = jnp.max(jnp.where(ok_t[..., None], ref_t, -jnp.inf), axis=1).T
    first = min(_FIRST_TILES, num_tiles)
    per_round = min(_TILES_PER_ROUND, num_tiles)
    margin = _GRID_MARGIN

    def bounds(q: Array) -> Array:  # (C, 3) -> (C, G) squared distances to the boxes
        gap = [jnp.maximum(jnp.maximum(lo[i][None] - q[:, i, None], q[:, i, None] - hi[i][None]), 0.0)
               for i in range(3)]
        return gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2]

    def merge(q, best, picked, fresh):
        """The k best of the current ``best`` (None: empty) and the points of the ``picked`` tiles (C, T)."""
        c, t = picked.shape
        pts = ref_t[picked].reshape(c, t * per_tile, 3)
        ok = (ok_t[picked] & fresh[..., None]).reshape(c, t * per_tile)
        ids = tiles[picked].reshape(c, t * per_tile)
        d = jnp.where(ok, sum((q[:, None, i] - pts[..., i]) ** 2 for i in range(3)), jnp.inf)
        if best is not None:  # the current best first: TopK then rarely replaces an entry
            d = jnp.concatenate([best[0], d], axis=1)
            ids = jnp.concatenate([best[1], ids], axis=1)
            ok = jnp.concatenate([best[2], ok], axis=1)
        neg_d, pos = jax.lax.top_k(-d, k)
        return -neg_d, jnp.take_along_axis(ids, pos, axis=1), jnp.take_along_axis(ok, pos, axis=1)

    def finish(q, bound, best):
        """Rounds of the nearest unopened tiles (``bound`` is +inf for opened ones) until done."""
        rows = jnp.arange(q.shape[0])[:, None]

        def more(state):
            bound, best = state
            return jnp.any(jnp.min(bound, axis=1) < best[0][:, -1] * margin)

        def another_round(state):
            bound, best = state
            neg, picked = jax.lax.top_k(-bound, per_round)
            return bound.at[rows, picked].set(jnp.inf), merge(q, best, picked, jnp.isfinite(neg))

        # Terminates: every round opens a tile, and with all opened every bound is +inf.
        return jax.lax.while_loop(more, another_round, (bound, best))[1]

    def block(q: Array) -> Tuple[Array, Array]:  # (C, 3) -> (C, k), (C, k)
        c = q.shape[0]
        take = min(first + 1, num_tiles)
        neg, order = jax.lax.top_k(-bounds(q), take)
        # The barrier keeps XLA from folding the slices below into the top_k's own slice: with
        # two slices of one sort it no longer recognises a top-k and sorts every row in full.
        neg, order = jax.lax.optimization_barrier((neg, order))
        picked = order[:, :first]
        best = merge(q, None, picked, jnp.isfinite(neg[:, :first]))
        if take == first:  # every tile opened
            return best[1], best[2]
        need = -neg[:, first] < best[0][:, -1] * margin
        cap = max(1, min(c, int(math.ceil(c * _STRAGGLER_SHARE))))

        def pending(state):
            return jnp.any(state[0])

        def serve(state):
            """Finish the search of up to ``cap`` queries still in need (a compact batch)."""
            need, best = state
            sel = jnp.nonzero(need, size=cap, fill_value=c)[0]
            live = sel < c
            sel_c = jnp.minimum(sel, c - 1)
            qs = q[sel_c]
            bound = bounds(qs).at[jnp.arange(cap)[:, None], picked[sel_c]].set(jnp.inf)
            bound = jnp.where(live[:, None], bound, jnp.inf)  # padding slots open nothing
            sub = finish(qs, bound, tuple(x[sel_c] for x in best))
            target = jnp.where(live, sel, c)  # out of range for padding: dropped
            best = tuple(x.at[target].set(y, mode="drop") for x, y in zip(best, sub))
            return need.at[target].set(False, mode="drop"), best

        _, best = jax.lax.while_loop(pending, serve, (need, best))
        return best[1], best[2]

    num_query = query.shape[0]
    # A block of ``chunk`` queries holds chunk × (G + k + 4·P) values (P points per tile) —
    # far below the brute force's chunk × N, so the same ``chunk`` bounds memory here too.
    if num_query <= chunk:
        return block(query)
    num_chunks = -(-num_query // chunk)
    padded = jnp.concatenate([query, jnp.zeros((num_chunks * chunk - num_query, 3), query.dtype)])
    idx, ok = jax.lax.map(block, padded.reshape(num_chunks, chunk, 3))
    return idx.reshape(num_chunks * chunk, k)[:num_query], ok.reshape(num_chunks * chunk, k)[:num_query]


def knn(
    query: Array,
    ref: Array,
    k: int,
    *,
    ref_valid: Optional[Array] = None,
    chunk: int = 1024,
    ref_grid: Optional[Tuple[int, int]] = None,
) -> Tuple[Array, Array]:
    """The k nearest valid reference points of every query point, by brute force.

    Squared distances are ranked through the expansion ``|x|² + |y|² − 2 x·y`` (as one
    augmented matmul, see ``_select_neighbours``) and ``lax.top_k``, in
    chunks of ``chunk`` queries (memory O(chunk × N_ref)); the distances returned are then
    recomputed exactly for the selected pairs and are differentiable w.r.t. both clouds
    (the selection itself is piecewise constant). Invalid references are never returned:
    if fewer than k references are valid, the extra slots have ``sq_dist = inf`` and
    ``idx = -1`` (consumers must mask them, e.g. with ``jnp.isfinite``). Ties (duplicate
    points) are broken arbitrarily.

    Args:
      query: (Q, 3) query points.
      ref: (N, 3) reference points.
      k: neighbours per query (static, ``k <= N``).
      ref_valid: (N,) boolean mask of usable references; all when None.
      chunk: queries per block (static).
      ref_grid: ``(H, W)`` when ``ref`` is the row-major flattening of an H × W grid of
        points (a panorama's cloud, N = H·W): the same exact neighbours are then found by a
        tile-pruned search (``_select_neighbours_grid``) instead of scoring all N.

    Returns:
      ``(sq_dists (Q, k), idx (Q, k) int32)``, nearest first.
    """
    _check_cloud("query", query)
    _check_cloud("ref", ref)
    n = ref.shape[0]
    ref_valid = _check_mask("ref_valid", ref_valid, n)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}] (the number of reference points), got {k}")
    if chunk < 1:
        raise ValueError(f"chunk must be positive, got {chunk}")
    if ref_grid is not None:
        height, width = (int(v) for v in ref_grid)
        if height * width != n:
            raise ValueError(f"ref_grid {tuple(ref_grid)} has {height * width} points but ref has {n}")
        idx, found = _select_neighbours_grid(query, ref, ref_valid, k, (height, width), chunk)
    else:
        idx = _select_neighbours(query, ref, ref_valid, k, chunk)
        found = ref_valid[idx]
    diff = query[:, None, :] - ref[idx]
    sq = _dot3(diff, diff)
    return jnp.where(found, sq, jnp.inf), jnp.where(found, idx, -1).astype(jnp.int32)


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
    """
    _check_cloud("x", x)
    _check_cloud("y", y)
    x_valid = _check_mask("x_valid", x_valid, x.shape[0])
    y_valid = _check_mask("y_valid", y_valid, y.shape[0])
    out = _one_way(x, y, x_valid, y_valid, max_sq_dist, chunk)
    if symmetric:
        out = out + _one_way(y, x, y_valid, x_valid, max_sq_dist, chunk)
    return out


@jax.custom_jvp
def smallest_eigenvector(cov: Array) -> Array:
    """Unit eigenvector (3,) of the smallest eigenvalue of a symmetric (3, 3) matrix.

    The value comes from ``jnp.linalg.eigh``. Its derivative is a custom JVP: JAX's eigh
    derivative builds the full ``1 / (λ_j − λ_i)`` matrix, which is inf whenever the two
    *larger* eigenvalues coincide (an isotropic planar patch, a regular grid) and then
    turns into NaN (0 · inf) in reverse mode even though the smallest eigenvector is
    perfectly well defined there. We use only the gaps to the smallest eigenvalue,
    ``dv₀ = Σ_{j>0} v_j (v_jᵀ dC v₀) / (λ₀ − λ_j)``, and drop terms whose gap vanishes
    (a degenerate normal: collinear or coincident points), where the normal is undefined.
    """
    return jnp.linalg.eigh(cov)[1][:, 0]


@smallest_eigenvector.defjvp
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
    size = _dot3(crosses, crosses)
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
    t00, t01, t11 = _dot3(e1, a_e1), _dot3(e1, a_e2), _dot3(e2, a_e2)
    theta = 0.5 * jnp.arctan2(2.0 * t01, t00 - t11)  # diagonalises [[t00, t01], [t01, t11]]
    c, s = jnp.cos(theta), jnp.sin(theta)
    w_a, w_b = c * e1 + s * e2, c * e2 - s * e1
    mu_a, mu_b = _dot3(w_a, _matvec3(a, w_a)), _dot3(w_b, _matvec3(a, w_b))
    low, high = jnp.where(mu_a <= mu_b, 1.0, 0.0), jnp.where(mu_a <= mu_b, 0.0, 1.0)
    w_low, w_high = low * w_a + high * w_b, high * w_a + low * w_b
    v = jnp.where(max_first, jnp.stack([w_low, w_high, u], axis=1), jnp.stack([u, w_low, w_high], axis=1))
    # Rayleigh quotients of the unscaled matrix: exact eigenvalues of the returned vectors.
    w = jnp.stack([_dot3(v[:, j], _matvec3(cov, v[:, j])) for j in range(3)])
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
    coef = jnp.stack([_dot3(v[:, 1], d_v0), _dot3(v[:, 2], d_v0)]) / jnp.where(ok, -gaps, 1.0)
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
    """
    _check_cloud("points", points)
    n = points.shape[0]
    valid = _check_mask("valid", valid, n)
    if reference is None:
        reference, reference_valid = points, valid
    else:
        _check_cloud("reference", reference)
        reference_valid = _check_mask("reference_valid", reference_valid, reference.shape[0])
    if k < 3:
        raise ValueError(f"k must be at least 3 to define a plane, got {k}")
    sq, idx = knn(points, reference, k, ref_valid=reference_valid, chunk=chunk, ref_grid=reference_grid)
    found = jnp.isfinite(sq)[..., None]  # (N, k, 1)
    count = jnp.sum(found, axis=1)  # (N, 1)
    neighbours = jnp.where(found, reference[jnp.maximum(idx, 0)], 0.0)  # (N, k, 3)
    centroid = jnp.sum(neighbours, axis=1) / jnp.maximum(count, 1)
    centred = jnp.where(found, neighbours - centroid[:, None, :], 0.0)
    # (N, 3, 3) by component (``_dot3``: an einsum here is a batched GEMM of 3 × k matrices).
    cov = jnp.stack([jnp.stack([jnp.sum(centred[..., i] * centred[..., j], axis=1) for j in range(3)], -1)
                     for i in range(3)], -2) / jnp.maximum(count, 1)[..., None]
    defined = valid & (count[:, 0] >= 3)
    # Undefined points may have a zero or rank-1 covariance; the guarded derivative keeps
    # that finite, and their output is replaced by 0 below. Closed form, not LAPACK's eigh:
    # same normals, ≈ 25× faster on CPU (``_eigh_3x3``).
    normals = jax.vmap(_smallest_eigenvector_3x3)(cov)
    facing_away = _dot3(normals, points)[:, None] > 0
    normals = jnp.where(facing_away, -normals, normals)
    return jnp.where(defined[:, None], normals, 0.0)
