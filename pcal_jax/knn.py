"""k nearest neighbours of masked point clouds: one ``knn()``, the search backend chosen inside.

Clouds are fixed-shape (N, 3) arrays with an (N,) boolean validity mask, so everything
jit-compiles once per shape and batches with ``jax.vmap``. Three searches return the same
neighbours:

* ``brute``: a chunked score matrix and ``lax.top_k``. A KD-tree does not jit or
  differentiate, and for clouds of a few thousand points one matmul per chunk is fast.
* ``grid``: when the references are a panorama's points in row-major pixel order, tiles of
  neighbouring pixels are pruned by their bounding boxes (``_select_neighbours_grid``); on
  CPU it runs as a native XLA custom call (``pcal_jax.native``) where one is built.
* ``grid_xla``: the grid search in XLA ops only (any platform; what ``grid`` falls back to).

Selection carries no gradient; the distances returned are recomputed exactly as
``Σ (x − y)²`` of the selected pairs: the score expansion cancels catastrophically for nearby
points far from the origin, and the recomputed form has a clean gradient (0, not NaN, at
coincident points — no norm of a difference is ever taken).
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import native, validate

Array = jax.Array

__all__ = ["knn", "BACKENDS"]


def check_cloud(name: str, points: Array) -> None:
    """Always (static): ``points`` is a floating-point (N, 3) cloud (vmap for a batch of clouds)."""
    if not hasattr(points, "ndim"):
        raise TypeError(f"{name} must be an array (N, 3), got {type(points).__name__}")
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"{name} must be a point cloud of shape (N, 3), got shape {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        raise TypeError(f"{name} must be floating point, got dtype {points.dtype}")


def check_cloud_values(name: str, points: Array, mask: Array) -> None:
    """Eager only (a traced cloud passes unchecked): the points where ``mask`` holds are finite.

    Masked-out points may hold anything (they are never used)."""
    if isinstance(points, jax.core.Tracer) or isinstance(mask, jax.core.Tracer):
        return
    values, used = np.asarray(points, dtype=np.float64), np.asarray(mask)
    bad = used & ~np.isfinite(values).all(axis=-1)
    if bad.any():
        raise ValueError(f"{name} must hold finite points where valid, got {int(bad.sum())} of {len(values)} "
                         f"with NaN/inf (first: point {int(np.argmax(bad))} = {values[np.argmax(bad)].tolist()})")


def check_mask(name: str, mask: Optional[Array], size: int) -> Array:
    if mask is None:
        return jnp.ones((size,), dtype=bool)
    if mask.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},) to match its cloud, got shape {mask.shape}")
    if mask.dtype != jnp.bool_:
        raise TypeError(f"{name} must be a boolean mask, got dtype {mask.dtype}")
    return mask

def dot3(a: Array, b: Array) -> Array:
    """``Σ_i a[..., i] b[..., i]`` over a last axis of size 3, written out by component.

    ``jnp.sum(a * b, -1)``, ``einsum`` and ``@`` on such tiny axes become batched dots that
    XLA's CPU backend hands to a GEMM library (YNNPACK) one 3-vector at a time; the written-out
    form fuses into plain loops: 3-7× faster forward and backward at the losses' shapes.
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]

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
    point) (``python -m experiments.bench --sections knn`` measures it).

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


# Backends of ``knn``; "auto" picks one from the clouds' layout and size.
BACKENDS = ("auto", "brute", "grid", "grid_xla")
# Below this many grid points scoring every reference is cheaper than pruning tiles
# (BENCHMARKS.md, the knn block).
GRID_MIN_POINTS = 4096


def knn(
    query: Array,
    ref: Array,
    k: int,
    *,
    ref_valid: Optional[Array] = None,
    chunk: int = 1024,
    ref_grid: Optional[Tuple[int, int]] = None,
    backend: str = "auto",
) -> Tuple[Array, Array]:
    """The k nearest valid reference points of every query point (exact).

    Every backend returns the same neighbours (ties aside); the distances returned are
    recomputed exactly for the selected pairs and are differentiable w.r.t. both clouds (the
    selection itself is piecewise constant). Invalid references are never returned: if fewer
    than k references are valid, the extra slots have ``sq_dist = inf`` and ``idx = -1``
    (consumers must mask them, e.g. with ``jnp.isfinite``).

    Args:
      query: (Q, 3) query points.
      ref: (N, 3) reference points.
      k: neighbours per query (static, ``k <= N``).
      ref_valid: (N,) boolean mask of usable references; all when None.
      chunk: queries per block (static): memory O(chunk × N) for brute force.
      ref_grid: ``(H, W)`` when ``ref`` is the row-major flattening of an H × W grid of
        points (a panorama's cloud, N = H·W); enables the grid backends.
      backend: "brute" scores every reference (``_select_neighbours``); "grid" prunes pixel
        tiles (``_select_neighbours_grid``, native on CPU where built); "grid_xla" the same
        in XLA ops only; "auto" is "grid" when ``ref_grid`` is given and N ≥
        ``GRID_MIN_POINTS``, else "brute".

    Returns:
      ``(sq_dists (Q, k), idx (Q, k) int32)``, nearest first.

    Checked always (under jit too): shapes and dtypes of the clouds and mask, ``k`` an integer
    in [1, N], ``chunk`` a positive integer, ``ref_grid`` two positive integers with H·W = N,
    the backend's name. Eagerly only: the valid reference points are finite (a NaN reference
    would corrupt every query's search). A non-finite query point is not an error: it affects
    only its own row (NaN distances with "brute"; inf and idx −1, no neighbour found, with the
    grid searches).
    """
    check_cloud("query", query)
    check_cloud("ref", ref)
    n = ref.shape[0]
    ref_valid = check_mask("ref_valid", ref_valid, n)
    validate.number("knn: k", k, integer=True, positive=True)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}] (the number of reference points), got {k}")
    validate.number("knn: chunk", chunk, integer=True, positive=True)
    if backend not in BACKENDS:
        raise ValueError(f"unknown kNN backend {backend!r}; valid: {', '.join(BACKENDS)}")
    check_cloud_values("ref", ref, ref_valid)
    if ref_grid is not None:
        if isinstance(ref_grid, (str, bytes)) or len(ref_grid) != 2:
            raise ValueError(f"knn: ref_grid must be (H, W), got {ref_grid!r}")
        height, width = (validate.number(f"knn: ref_grid[{i}]", v, integer=True, positive=True)
                         for i, v in enumerate(ref_grid))
        if height * width != n:
            raise ValueError(f"ref_grid {tuple(ref_grid)} has {height * width} points but ref has {n}")
        ref_grid = (height, width)
    elif backend in ("grid", "grid_xla"):
        raise ValueError(f"backend {backend!r} needs ref_grid=(H, W), the references' pixel layout")
    if backend == "auto":
        backend = "grid" if ref_grid is not None and n >= GRID_MIN_POINTS else "brute"
    if backend == "brute":
        idx = _select_neighbours(query, ref, ref_valid, k, chunk)
        found = ref_valid[idx]
    elif backend == "grid":
        idx, found = _select_neighbours_grid(query, ref, ref_valid, k, ref_grid, chunk)
    else:
        idx, found = _select_neighbours_grid_xla(query, ref, ref_valid, k, ref_grid, chunk)
    diff = query[:, None, :] - ref[idx]
    sq = dot3(diff, diff)
    return jnp.where(found, sq, jnp.inf), jnp.where(found, idx, -1).astype(jnp.int32)
