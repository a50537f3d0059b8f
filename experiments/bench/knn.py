"""The geometry losses' cost and accuracy: kNN / Chamfer vs points per cloud (knn), and the
M-point losses against their full-resolution value (subsample)."""

from __future__ import annotations

from typing import Any, Dict, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import lib
from experiments.bench.inputs import rendered_batch, source_network, target_images
from experiments.bench.presets import task_preset, task_repeats
from experiments.bench.render import fmt_s, render_each, table
from experiments.bench.runner import Section, one_task
from experiments.bench.timing import block, compile_jitted, median_time
from pcal_jax import native, pointcloud, sphere, warp
from pcal_jax.model import MODEL_PRESETS, make_model

# ------------------------------------------------------------------------------ kNN cost


def task_knn(task: Mapping[str, Any]) -> Dict[str, Any]:
    """kNN and Chamfer + normal cost vs M points per cloud.

    Three measurements per M, each for ``clouds`` clouds per call (vmapped, as in a step):
    brute-force top-15 of M random queries among M random points (the search against
    subsampled references); top-15 of M queries among a whole panorama's points (H·W
    references, as the losses use them), brute force and with the tile-pruned grid search;
    and the Chamfer + normal loss with M queries, value and gradient w.r.t. both depth maps.
    Panoramas are rendered at the preset's resolution, views forward-splatted.
    """
    preset = task_preset(task)
    points = list(task.get("points", preset.knn_points))
    clouds = int(task.get("clouds", preset.knn_clouds))
    repeats = task_repeats(task, preset, fewer=True)
    knobs = lib.knobs(preset.adapt)
    k, chunk = knobs.num_neighbors, knobs.knn_chunk
    height, width = MODEL_PRESETS[preset.model].resolution
    images, depths = rendered_batch(1, height, width, seed=300)
    image, depth = jnp.asarray(images[0]), jnp.asarray(depths[0])
    keys = jax.random.split(jax.random.PRNGKey(1), clouds)
    poses = [warp.sample_relative_pose(key, max_translation=knobs.max_translation) for key in keys]
    rotation = jnp.stack([p[0] for p in poses])
    translation = jnp.stack([p[1] for p in poses])
    _, view_depth, view_valid = jax.jit(jax.vmap(lambda r, t: warp.synthesize_view(image, depth, r, t)))(
        rotation, translation)
    depth_b = jnp.broadcast_to(depth, view_depth.shape)
    dense = jax.vmap(lambda d: sphere.depth_to_points(d).reshape(-1, 3))(view_depth)
    dense_ok = (view_valid & (view_depth > 0)).reshape(clouds, -1)

    def measure(fn, *args):
        compiled, compile_s = compile_jitted(jax.jit(fn), *args)
        block(compiled(*args))
        return median_time(compiled, args, repeats), compile_s

    def grid_search(q, r, v):
        return lib.knn(q, r, k, ref_valid=v, chunk=chunk, ref_grid=(height, width), backend="grid")

    rows = []
    for m in points:
        row = {"M": m}
        xs = jax.random.normal(jax.random.PRNGKey(2), (clouds, m, 3))
        ys = jax.random.normal(jax.random.PRNGKey(3), (clouds, m, 3))
        row["knn_s"], _ = measure(jax.vmap(lambda q, r: lib.knn(q, r, k, chunk=chunk)), xs, ys)
        if m <= height * width:
            queries = jax.vmap(lambda key, pts, ok: pointcloud.subsample(key, pts, ok, m)[0])(keys, dense, dense_ok)
            if m * height * width <= 2 ** 27:  # brute force against H·W points: memory and time grow as M·N
                row["dense_brute_s"], _ = measure(jax.vmap(
                    lambda q, r, v: lib.knn(q, r, k, ref_valid=v, chunk=chunk)), queries, dense, dense_ok)
            with native.disabled():  # traced here, inside the block: the XLA-ops search
                row["dense_grid_xla_s"], _ = measure(jax.vmap(grid_search), queries, dense, dense_ok)
            if native.enabled():
                row["dense_grid_s"], _ = measure(jax.vmap(grid_search), queries, dense, dense_ok)

            def loss(d, vd, m=m):
                c, nrm = jax.vmap(lambda key, a, bb, v, r, t: lib.chamfer_normal(
                    key, a, bb, v, r, t, num_points=m, num_neighbors=k, max_sq_dist=knobs.max_sq_dist,
                    chunk=chunk))(keys, d, vd, view_valid, rotation, translation)
                return jnp.sum(c + nrm)

            row["chamfer_normal_fwdbwd_s"], row["compile_s"] = measure(
                jax.value_and_grad(loss, argnums=(0, 1)), depth_b, view_depth)
        rows.append(row)
    return {"clouds": clouds, "k": k, "chunk": chunk, "resolution": [height, width], "rows": rows}


# ------------------------------------------------------------------------------ the full-resolution reference


def _weighted_mean(values, mask, weights):
    """``Σ w·v / Σ w`` over ``mask`` (0 when nothing is in it)."""
    w = jnp.where(mask, weights, 0.0)
    total = jnp.sum(w)
    return jnp.sum(w * jnp.where(mask, values, 0.0)) / jnp.where(total > 0, total, 1.0)


def _dot3(a, b):
    # By component: a reduction over a size-3 axis becomes a batched GEMM of 3-vectors on CPU.
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _plane_normals_in_view(normals, rotation):
    """Unit normals (M, 3) in the view frame ``p ↦ Rᵀ (p − t)`` of D̂'s planes n·p = c: ``R⁻¹ n``.

    Zero (undefined) normals stay zero, with a zero gradient.
    """
    inverse = jnp.linalg.inv(rotation)
    out = normals[:, 0:1] * inverse[:, 0] + normals[:, 1:2] * inverse[:, 1] + normals[:, 2:3] * inverse[:, 2]
    norm_sq = _dot3(out, out)
    positive = norm_sq > 0
    return out * jnp.where(positive, jax.lax.rsqrt(jnp.where(positive, norm_sq, 1.0)), 0.0)[:, None]


def weighted_full_chamfer_normal(depth, view_depth, view_valid, rotation, translation, *, num_neighbors: int,
                                 max_sq_dist: float, chunk: int = 1024):
    """What the M-point Chamfer / normal losses estimate, evaluated on every pixel: ``(chamfer, normal)``.

    The losses draw M query pixels of D̂ with probability ∝ cos(latitude) (solid angle), so
    as M grows they tend to the solid-angle-weighted mean over all pixels — not to the plain
    per-pixel mean that ``num_points = H·W`` computes (every pixel drawn once, poles
    over-weighted). The losses' formulas with every pixel of D̂ a query weighted by
    cos(latitude): references are every valid pixel of D_warp, pairs whose nearest squared
    distance is not below ``max_sq_dist`` are dropped, the normals are the PCA normals of D̂'s
    full cloud moved into the view (``R⁻¹ n``), the normal term the point-to-plane distance to
    the ``num_neighbors`` nearest view points.
    """
    height, width = depth.shape
    _, lat = sphere.pixel_lonlat(height, width)
    weight = jnp.cos(lat).reshape(-1)
    grid = (height, width)
    p = sphere.depth_to_points(depth).reshape(-1, 3)
    p_ok = (depth > 0).reshape(-1)
    normals = pointcloud.estimate_normals(p, num_neighbors, valid=p_ok, chunk=chunk, reference_grid=grid)
    x = warp.transform_points(p, rotation, translation)  # Rᵀ (p − t)
    y = sphere.depth_to_points(view_depth).reshape(-1, 3)
    y_ok = (view_valid & (view_depth > 0)).reshape(-1)
    sq, idx = lib.knn(x, y, num_neighbors, ref_valid=y_ok, chunk=chunk, ref_grid=grid)  # backend "auto"
    nearest = sq[:, 0]
    used = p_ok & (nearest < max_sq_dist)  # inf (no valid reference) fails the test too
    chamfer = _weighted_mean(nearest, used, weight)
    found = jnp.isfinite(sq)
    offsets = jnp.where(found[..., None], y[jnp.maximum(idx, 0)] - x[:, None, :], 0.0)  # empty slots: 0
    plane_dist = jnp.abs(_dot3(_plane_normals_in_view(normals, rotation)[:, None, :], offsets))
    pairs = (used & jnp.any(normals != 0, axis=-1))[:, None] & found
    normal = _weighted_mean(plane_dist, pairs, jnp.broadcast_to(weight[:, None], pairs.shape))
    return chamfer, normal


# ------------------------------------------------------------------------------ subsampled vs full


def task_subsample(task: Mapping[str, Any]) -> Dict[str, Any]:
    """M-point Chamfer and normal losses against their full-resolution values, and their gradients.

    The network's real predictions (the shipped source checkpoint when present) on target
    images and on pose views of them. Values: mean ± std over subsampling keys. Gradients:
    w.r.t. the network's parameters (what adaptation follows), cosine to the full-resolution
    gradient — one key's, and the mean over the keys'.
    """
    preset = task_preset(task)
    model = make_model(preset.model)
    height, width = model.config.resolution
    variables, source = source_network(preset.model)
    images_np, _, data_source = target_images(preset.model, int(task.get("images", 2)))
    images = jnp.asarray(images_np)
    cfg = lib.with_knobs(preset.adapt, num_views=int(task.get("views", 4)))
    knobs = lib.knobs(cfg)
    b, n = len(images), knobs.num_views
    seeds = int(task.get("seeds", 4))

    def predict(params, x):
        return model.apply({"params": params, "batch_stats": variables["batch_stats"]}, x, train=False)

    depth0 = jax.jit(predict)(variables["params"], images)
    views = jax.vmap(lambda k, im, d: lib.make_views(k, im, d, cfg, rigid=True))(  # pose views only
        jax.random.split(jax.random.PRNGKey(5), b), images, depth0)
    flat = lambda a: a.reshape((b * n,) + a.shape[2:])  # noqa: E731
    view_images, valid, rot, trans = flat(views.images), flat(views.valid), flat(views.rotation), flat(views.translation)

    def terms(params, loss_fn, keys):
        depth = predict(params, images)
        d_rep = jnp.repeat(depth[:, None], n, axis=1).reshape(b * n, height, width)
        vd = predict(params, view_images)
        c, nrm = jax.vmap(loss_fn)(keys, d_rep, vd, valid, rot, trans)
        return jnp.mean(c) + jnp.mean(nrm), (jnp.mean(c), jnp.mean(nrm))

    def flat_grad(g):
        return jnp.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(g)])

    full_fn = lambda _, d, v, va, r, t: weighted_full_chamfer_normal(  # noqa: E731
        d, v, va, r, t, num_neighbors=knobs.num_neighbors, max_sq_dist=knobs.max_sq_dist)
    no_keys = jax.random.split(jax.random.PRNGKey(0), b * n)
    (_, (ref_c, ref_n)), ref_g = jax.jit(jax.value_and_grad(lambda p: terms(p, full_fn, no_keys), has_aux=True))(
        variables["params"])
    ref_g = flat_grad(ref_g)
    cosine = lambda g: float(jnp.vdot(g, ref_g) / jnp.sqrt(jnp.vdot(g, g) * jnp.vdot(ref_g, ref_g)))  # noqa: E731
    full = height * width
    rows = []
    for m in list(task.get("points", preset.subsample_points)) + [full]:
        def sampled(params, key, m=m):
            fn = lambda k, d, v, va, r, t: lib.chamfer_normal(  # noqa: E731
                k, d, v, va, r, t, num_points=m, num_neighbors=knobs.num_neighbors, max_sq_dist=knobs.max_sq_dist,
                chunk=knobs.knn_chunk)
            return terms(params, fn, jax.random.split(key, b * n))

        grad_fn = jax.jit(jax.value_and_grad(sampled, has_aux=True))
        cs, ns, cos, gsum = [], [], [], 0.0
        for s in range(seeds if m < full else 1):
            (_, (c, nrm)), g = grad_fn(variables["params"], jax.random.PRNGKey(10 + s))
            g = flat_grad(g)
            cs.append(float(c))
            ns.append(float(nrm))
            cos.append(cosine(g))
            gsum = gsum + g
        rows.append({"M": m, "chamfer_mean": float(np.mean(cs)), "chamfer_std": float(np.std(cs)),
                     "normal_mean": float(np.mean(ns)), "normal_std": float(np.std(ns)),
                     "grad_cosine": float(np.mean(cos)), "mean_grad_cosine": cosine(gsum)})
    return {"full_points": full, "chamfer_full": float(ref_c), "normal_full": float(ref_n), "rows": rows,
            "network": source, "data": data_source, "views": b * n, "seeds": seeds}


TASKS = {"knn": task_knn, "subsample": task_subsample}

# ------------------------------------------------------------------------------ tables


def render_knn(results, preset) -> str:
    def one(r):
        c = r["clouds"]

        def per(row, key):
            return fmt_s(row[key] / c) if key in row else "—"

        def ratio(row, fast):
            return f"{row['dense_brute_s'] / row[fast]:.1f}×" if "dense_brute_s" in row and fast in row else "—"

        rows = [[row["M"], per(row, "knn_s"), per(row, "dense_brute_s"), per(row, "dense_grid_xla_s"),
                 ratio(row, "dense_grid_xla_s"), per(row, "dense_grid_s"), ratio(row, "dense_grid_s"),
                 per(row, "chamfer_normal_fwdbwd_s")] for row in r["rows"]]
        h, w = r["resolution"]
        return (f"Times per cloud ({c} clouds per call, vmapped as in a step), k = {r['k']}, query chunk "
                f"{r['chunk']}. `M × M`: brute-force top-{r['k']} of M random queries among M random points. "
                f"`M × {h}·{w}`: M queries among every pixel of a rendered {h}×{w} panorama's forward-splatted "
                f"view (the losses' dense references): brute force, and the tile-pruned grid search (same "
                f"neighbours; each query opens the tiles of smallest bound until none left can hold a nearer "
                f"point) written in XLA ops (`knn.knn(..., backend='grid_xla')`: 4 tiles at once, the few "
                f"queries not then provably done finish in compact batches) and as the native custom call "
                f"(`pcal_jax.native`, what `knn.knn` runs on CPU when it is built; — where it is not). "
                f"Speed-ups against brute force. `Chamfer + normal`: `losses.chamfer_normal_loss` with M "
                f"queries, value and gradient w.r.t. both depth maps (two dense searches, PCA normals).\n\n"
                + table(["M", "kNN M × M", f"kNN M × {h * w} brute", "grid, XLA ops", "speed-up",
                         "grid, native", "speed-up", "Chamfer + normal fwd+bwd"], rows))
    return render_each(results, one)


def render_subsample(results, preset) -> str:
    def one(r):
        rows = []
        for row in r["rows"]:
            label = f"{row['M']} (every pixel once)" if row["M"] == r["full_points"] else row["M"]
            rows.append([label, f"{row['chamfer_mean']:.5f} ± {row['chamfer_std']:.5f}",
                         f"{100 * (row['chamfer_mean'] / r['chamfer_full'] - 1):+.1f} %",
                         f"{row['normal_mean']:.5f} ± {row['normal_std']:.5f}",
                         f"{100 * (row['normal_mean'] / r['normal_full'] - 1):+.1f} %",
                         f"{row['grad_cosine']:.3f}", f"{row['mean_grad_cosine']:.3f}"])
        rows.append(["full, solid-angle weighted (reference)", f"{r['chamfer_full']:.5f}", "0",
                     f"{r['normal_full']:.5f}", "0", "1", "1"])
        return (f"Chamfer (m²) and normal (m) losses with M query points per view (references: every pixel) "
                f"against their full-resolution value, mean ± std over {r['seeds']} subsampling keys, "
                f"{r['views']} pose views of the network's own predictions; network: {r['network']}; images: "
                f"{r['data']}. The M-point losses draw queries ∝ cos(latitude), so the full-resolution value "
                f"they estimate is the solid-angle-weighted mean over every pixel "
                f"(`experiments.bench.knn.weighted_full_chamfer_normal`); `num_points = H·W` instead averages "
                f"every pixel once (poles over-weighted). `grad cos`: cosine between the gradient w.r.t. the "
                f"network's parameters and the reference's — of one key, and of the mean over the keys.\n\n"
                + table(["M", "Chamfer", "vs full", "normal", "vs full", "grad cos (1 key)",
                         "grad cos (mean of keys)"], rows))
    return render_each(results, one)


STUDIES = {
    "knn": Section("KD-free kNN / Chamfer vs points per cloud", one_task("knn"), render_knn),
    "subsample": Section("subsampled Chamfer/normal vs full resolution", one_task("subsample"), render_subsample),
}
