"""Depth metrics as the official PCal code computes them (inherited from UniFuse).

The official ``compute_depth_metrics`` (``train_utils.py`` of the PCal code, copied from
UniFuse's ``metrics.py``) does, on one batch:

1. keep the pixels with ``gt > 0`` (and inside an optional mask);
2. ``gt[gt < 0.1] = 0.1``; ``pred[pred < 0.1] = 0.1``; ``gt[gt > 10] = 10``; and then
   ``gt[pred > 10] = 10`` — a slip for ``pred[pred > 10] = 10``: predictions above 10 m
   are never clamped, and the ground truth of those pixels is overwritten with 10 m;
3. MAE = mean |gt − pred|, AbsRel = mean |gt − pred| / gt, SqRel = mean (gt − pred)² / gt,
   RMSE = sqrt(mean (gt − pred)²), RMSELog = sqrt(mean (log10 gt − log10 pred)²) (base 10),
   δᵢ = fraction of pixels with max(gt/pred, pred/gt) < 1.25ⁱ.

Here the corrected form is the default — both gt and pred clamped to
``[min_depth, max_depth]`` — and ``legacy_unifuse_clamp=True`` reproduces the slip exactly.
Pixels with gt in (0, min_depth) are *kept* (clamped up), as in the official code; only
``gt > 0`` and ``valid`` select pixels.

Aggregation over a data set (the one used everywhere in this project): every metric is
computed **per image** (a mean over that image's valid pixels), then averaged over images
with equal weight (``aggregate``). The official trainer pools the pixels of each batch
and weights batches by size, which is the same thing at evaluation batch size 1 and
differs from it otherwise (images with more valid pixels weigh more in a pooled batch).

All functions are jit-able: masked means, no boolean indexing. An image without any valid
pixel gets NaN metrics (the official code's mean of an empty tensor is NaN too) — drop such
images before aggregating, or ``aggregate`` propagates the NaN.

A NaN prediction at a selected pixel makes *every* metric of that image NaN (not only the
error means: the δ thresholds would otherwise count the pixel as a miss and stay finite
beside a NaN MAE). This holds eagerly and under jit/vmap alike, and ``aggregate`` carries
the NaN on. NaN predictions at pixels that are not selected (gt = 0, or outside ``valid``)
do not matter. A NaN ground-truth pixel fails ``gt > 0`` and is not selected (as 0 is).
"""

from __future__ import annotations

from typing import Dict, Iterable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

__all__ = ["METRIC_NAMES", "depth_metrics", "batch_depth_metrics", "aggregate", "format_table"]

# Names and order as in the paper's tables (experiments/paper/depth_tables.csv).
METRIC_NAMES = ("MAE", "AbsRel", "SqRel", "RMSE", "RMSELog", "delta1", "delta2", "delta3")


def depth_metrics(
    pred: Array,
    gt: Array,
    *,
    valid: Array | None = None,
    min_depth: float = 0.1,
    max_depth: float = 10.0,
    legacy_unifuse_clamp: bool = False,
) -> Dict[str, Array]:
    """The eight depth metrics of one image.

    Args:
      pred: (H, W) predicted range depth in metres.
      gt: (H, W) ground-truth range depth; 0 marks an invalid pixel.
      valid: optional (H, W) bool mask, ANDed with ``gt > 0``.
      min_depth, max_depth: clamping range (official: 0.1, 10).
      legacy_unifuse_clamp: reproduce the official ``gt[pred > max] = max`` slip (pred not
        clamped from above, gt overwritten where pred exceeds max_depth).

    Returns:
      dict ``METRIC_NAMES -> float32 scalar``; NaN where the image has no valid pixel, and
      every metric NaN (never a mix) where ``pred`` is NaN at any selected pixel.
    """
    pred = jnp.asarray(pred, jnp.float32)
    gt = jnp.asarray(gt, jnp.float32)
    if pred.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(f"depth_metrics takes one image: pred and gt (H, W) of equal shape, got {pred.shape} and {gt.shape}")
    mask = gt > 0
    if valid is not None:
        valid = jnp.asarray(valid)
        if valid.shape != gt.shape:
            raise ValueError(f"valid mask shape {valid.shape} != depth shape {gt.shape}")
        if valid.dtype != jnp.bool_:
            raise TypeError(f"valid must be a bool mask, got dtype {valid.dtype}")
        mask = mask & valid

    gt_c = jnp.clip(gt, min_depth, max_depth)
    if legacy_unifuse_clamp:
        pred_c = jnp.maximum(pred, min_depth)
        gt_c = jnp.where(pred_c > max_depth, max_depth, gt_c)
    else:
        pred_c = jnp.clip(pred, min_depth, max_depth)

    count = jnp.sum(mask)
    # Masked mean; the division is guarded so an empty image gives NaN by choice, not 0/0.
    denom = jnp.maximum(count, 1).astype(jnp.float32)

    def mean(x):
        return jnp.where(count > 0, jnp.sum(jnp.where(mask, x, 0.0)) / denom, jnp.nan)

    diff = gt_c - pred_c
    sq = diff * diff
    log_diff = jnp.log10(gt_c) - jnp.log10(pred_c)  # both >= min_depth > 0: finite
    ratio = jnp.maximum(gt_c / pred_c, pred_c / gt_c)
    values = {
        "MAE": mean(jnp.abs(diff)),
        "AbsRel": mean(jnp.abs(diff) / gt_c),
        "SqRel": mean(sq / gt_c),
        "RMSE": jnp.sqrt(mean(sq)),
        "RMSELog": jnp.sqrt(mean(log_diff * log_diff)),
        "delta1": mean((ratio < 1.25).astype(jnp.float32)),
        "delta2": mean((ratio < 1.25**2).astype(jnp.float32)),
        "delta3": mean((ratio < 1.25**3).astype(jnp.float32)),
    }
    # A NaN prediction at a selected pixel poisons every metric alike (no finite δ next to a
    # NaN MAE). Selecting with where leaves the values of NaN-free images bit for bit.
    nan_pred = jnp.any(mask & jnp.isnan(pred))
    return {name: jnp.where(nan_pred, jnp.nan, value) for name, value in values.items()}


def batch_depth_metrics(
    preds: Array,
    gts: Array,
    *,
    valid: Array | None = None,
    min_depth: float = 0.1,
    max_depth: float = 10.0,
    legacy_unifuse_clamp: bool = False,
) -> Dict[str, Array]:
    """Per-image metrics of a batch: (N, H, W) preds/gts [and valid] -> dict of (N,) arrays."""
    preds = jnp.asarray(preds)
    gts = jnp.asarray(gts)
    if preds.ndim != 3 or preds.shape != gts.shape:
        raise ValueError(f"batch_depth_metrics takes (N, H, W) preds and gts of equal shape, got {preds.shape} and {gts.shape}")
    kwargs = dict(min_depth=min_depth, max_depth=max_depth, legacy_unifuse_clamp=legacy_unifuse_clamp)
    if valid is None:
        return jax.vmap(lambda p, g: depth_metrics(p, g, **kwargs))(preds, gts)
    return jax.vmap(lambda p, g, v: depth_metrics(p, g, valid=v, **kwargs))(preds, gts, jnp.asarray(valid))


def aggregate(metrics: Iterable[Mapping[str, Array]] | Mapping[str, Array]) -> Dict[str, float]:
    """Mean over images of per-image metrics (the project's one aggregation).

    Args:
      metrics: a list of dicts from ``depth_metrics`` (scalars) and/or
        ``batch_depth_metrics`` ((N,) arrays), or a single such dict. Every image counts
        once, whatever batch it came in.

    Returns:
      dict ``METRIC_NAMES -> float`` (Python floats), plus ``"num_images"``.
    """
    if isinstance(metrics, Mapping):
        metrics = [metrics]
    columns = {name: [] for name in METRIC_NAMES}
    for entry in metrics:
        missing = [n for n in METRIC_NAMES if n not in entry]
        if missing:
            raise KeyError(f"metric dict lacks {missing}")
        for name in METRIC_NAMES:
            columns[name].append(np.atleast_1d(np.asarray(entry[name], np.float64)))
    if not columns["MAE"]:
        raise ValueError("aggregate needs at least one metric dict")
    values = {name: np.concatenate(cols) for name, cols in columns.items()}
    sizes = {v.shape for v in values.values()}
    if len(sizes) != 1:
        raise ValueError(f"metric columns have different numbers of images: {sizes}")
    out = {name: float(np.mean(v)) for name, v in values.items()}
    out["num_images"] = int(values["MAE"].shape[0])
    return out


def format_table(rows: Mapping[str, Mapping[str, float]], *, reference: str | None = None) -> str:
    """A fixed-width text table: one row per name, the eight metrics, and optionally the
    ratio of each row's MAE to the MAE of row ``reference``."""
    header = f"{'split':<16}" + "".join(f"{n:>9}" for n in METRIC_NAMES)
    if reference is not None:
        header += f"{'MAE/ref':>9}"
    lines = [header, "-" * len(header)]
    ref_mae = rows[reference]["MAE"] if reference is not None else None
    for name, m in rows.items():
        line = f"{name:<16}" + "".join(f"{m[n]:>9.4f}" for n in METRIC_NAMES)
        if reference is not None:
            line += f"{m['MAE'] / ref_mae:>9.2f}"
        lines.append(line)
    return "\n".join(lines)
