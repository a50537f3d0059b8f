"""depth_metrics against a literal NumPy transcription of the official code and hand values."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax.metrics import METRIC_NAMES, aggregate, batch_depth_metrics, depth_metrics, format_table


def _official(gt, pred, mask=None, depth_thres=10.0, fix=False):
    """The official compute_depth_metrics (PCal train_utils.py / UniFuse metrics.py) in NumPy,
    statement by statement: boolean indexing and in-place clamps. ``fix`` swaps the slip
    ``gt[pred > thres] = thres`` for ``pred[pred > thres] = thres``."""
    gt = np.array(gt, np.float64)
    pred = np.array(pred, np.float64)
    mask = gt > 0 if mask is None else (gt > 0) & mask
    gt = gt[mask]
    pred = pred[mask]
    gt[gt < 0.1] = 0.1
    pred[pred < 0.1] = 0.1
    gt[gt > depth_thres] = depth_thres
    if fix:
        pred[pred > depth_thres] = depth_thres
    else:
        gt[pred > depth_thres] = depth_thres
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "MAE": np.mean(np.abs(gt - pred)),
        "AbsRel": np.mean(np.abs(gt - pred) / gt),
        "SqRel": np.mean((gt - pred) ** 2 / gt),
        "RMSE": np.sqrt(np.mean((gt - pred) ** 2)),
        "RMSELog": np.sqrt(np.mean((np.log10(gt) - np.log10(pred)) ** 2)),
        "delta1": np.mean(thresh < 1.25),
        "delta2": np.mean(thresh < 1.25**2),
        "delta3": np.mean(thresh < 1.25**3),
    }


@chex.assert_max_traces(n=1)
def _corrected(pred, gt, valid):
    return depth_metrics(pred, gt, valid=valid)


@chex.assert_max_traces(n=1)
def _legacy(pred, gt, valid):
    return depth_metrics(pred, gt, valid=valid, legacy_unifuse_clamp=True)


@pytest.fixture(scope="module")
def jitted():
    """One compiled metric function per flag, shared by the tests; each traces once."""
    chex.clear_trace_counter()
    yield {False: jax.jit(_corrected), True: jax.jit(_legacy)}
    chex.clear_trace_counter()


def _hand_made(seed=0, shape=(6, 10)):
    """gt with holes (0), values below 0.1 and above 10; pred with negatives, tiny and > 10 values."""
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.05, 12.0, size=shape).astype(np.float32)
    gt[rng.random(shape) < 0.2] = 0.0
    gt[0, :3] = [0.03, 10.5, 11.0]
    pred = (gt * rng.uniform(0.6, 1.6, size=shape)).astype(np.float32)
    pred[1, :4] = [-0.5, 0.02, 14.0, 25.0]
    gt[1, :4] = [3.0, 2.0, 9.0, 4.0]
    return pred, gt


@pytest.mark.parametrize("legacy", [False, True])
@pytest.mark.parametrize("use_mask", [False, True])
def test_matches_official_code(jitted, legacy, use_mask):
    pred, gt = _hand_made()
    mask = np.random.default_rng(3).random(gt.shape) < 0.7 if use_mask else np.ones(gt.shape, bool)
    ours = jitted[legacy](pred, gt, mask)
    ref = _official(gt, pred, mask if use_mask else None, fix=not legacy)
    for name in METRIC_NAMES:
        np.testing.assert_allclose(float(ours[name]), ref[name], rtol=2e-5, atol=1e-6, err_msg=name)


def test_legacy_flag_changes_the_numbers_where_pred_exceeds_max(jitted):
    pred, gt = _hand_made()
    mask = np.ones(gt.shape, bool)
    fixed, legacy = jitted[False](pred, gt, mask), jitted[True](pred, gt, mask)
    assert float(legacy["MAE"]) != pytest.approx(float(fixed["MAE"]))
    # Without any prediction above 10 m, the slip is a no-op.
    pred_ok = np.minimum(pred, 9.0)
    a, b = jitted[False](pred_ok, gt, mask), jitted[True](pred_ok, gt, mask)
    for name in METRIC_NAMES:
        assert float(a[name]) == pytest.approx(float(b[name]), rel=1e-6)


def test_hand_derived_values():
    gt = jnp.array([[1.0, 2.0], [4.0, 0.0]])  # one invalid pixel
    m = depth_metrics(1.1 * gt, gt)
    assert float(m["MAE"]) == pytest.approx((0.1 + 0.2 + 0.4) / 3, rel=1e-5)
    assert float(m["AbsRel"]) == pytest.approx(0.1, rel=1e-5)
    assert float(m["SqRel"]) == pytest.approx((0.01 + 0.02 + 0.04) / 3, rel=1e-4)
    assert float(m["RMSE"]) == pytest.approx(np.sqrt((0.01 + 0.04 + 0.16) / 3), rel=1e-5)
    assert float(m["RMSELog"]) == pytest.approx(np.log10(1.1), rel=1e-4)  # log10, not ln
    assert float(m["delta1"]) == 1.0
    m = depth_metrics(2.0 * gt, gt)  # ratio 2: fails 1.25 and 1.5625, passes 1.953125? no
    assert (float(m["delta1"]), float(m["delta2"]), float(m["delta3"])) == (0.0, 0.0, 0.0)
    m = depth_metrics(1.5 * gt, gt)  # ratio 1.5: fails 1.25, passes 1.5625
    assert (float(m["delta1"]), float(m["delta2"]), float(m["delta3"])) == (0.0, 1.0, 1.0)
    # Clamping: gt 20 m and pred 30 m both become 10 m (corrected form): a perfect pixel.
    m = depth_metrics(jnp.array([[30.0]]), jnp.array([[20.0]]))
    assert float(m["MAE"]) == 0.0 and float(m["delta1"]) == 1.0
    # Legacy: pred 30 m stays 30, gt is set to 10: error 20 m.
    m = depth_metrics(jnp.array([[30.0]]), jnp.array([[5.0]]), legacy_unifuse_clamp=True)
    assert float(m["MAE"]) == pytest.approx(20.0)


def test_masked_pixels_do_not_matter_and_empty_image_is_nan():
    gt = jnp.array([[1.0, 2.0, 3.0]])
    valid = jnp.array([[True, True, False]])
    a = depth_metrics(jnp.array([[1.0, 2.0, 99.0]]), gt, valid=valid)
    b = depth_metrics(jnp.array([[1.0, 2.0, jnp.nan]]), gt, valid=valid)
    assert float(a["MAE"]) == float(b["MAE"]) == 0.0
    empty = depth_metrics(gt, jnp.zeros_like(gt))
    assert all(np.isnan(float(empty[n])) for n in METRIC_NAMES)


def test_batch_is_vmap_of_single_and_aggregate_is_mean_of_image_means():
    preds = np.stack([_hand_made(s)[0] for s in range(3)])
    gts = np.stack([_hand_made(s)[1] for s in range(3)])
    batch = jax.jit(batch_depth_metrics)(preds, gts)
    singles = [depth_metrics(p, g) for p, g in zip(preds, gts)]
    for name in METRIC_NAMES:
        np.testing.assert_allclose(batch[name], [float(s[name]) for s in singles], rtol=1e-6)
    agg = aggregate([batch])
    assert agg["num_images"] == 3
    for name in METRIC_NAMES:
        expected = np.mean([_official(g, p, fix=True)[name] for p, g in zip(preds, gts)])
        assert agg[name] == pytest.approx(expected, rel=2e-5)
    # Mixing batch dicts and single dicts counts every image once.
    mixed = aggregate([{k: v[:2] for k, v in batch.items()}, singles[2]])
    assert mixed == pytest.approx(agg)
    valid = np.ones(gts.shape, bool)
    valid[:, :, :5] = False
    masked = batch_depth_metrics(preds, gts, valid=valid)
    np.testing.assert_allclose(masked["MAE"], [_official(g, p, v, fix=True)["MAE"] for p, g, v in zip(preds, gts, valid)], rtol=2e-5)


def test_bad_input_errors():
    with pytest.raises(ValueError, match="one image"):
        depth_metrics(jnp.zeros((2, 4, 4)), jnp.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="equal shape"):
        depth_metrics(jnp.zeros((4, 4)), jnp.zeros((4, 5)))
    with pytest.raises(TypeError, match="bool"):
        depth_metrics(jnp.ones((4, 4)), jnp.ones((4, 4)), valid=jnp.ones((4, 4)))
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        batch_depth_metrics(jnp.zeros((4, 4)), jnp.zeros((4, 4)))
    with pytest.raises(KeyError, match="lacks"):
        aggregate([{"MAE": 1.0}])
    with pytest.raises(ValueError, match="at least one"):
        aggregate([])


def test_format_table_lists_rows_and_ratio():
    row = {n: 1.0 for n in METRIC_NAMES}
    text = format_table({"source_val": row, "target": {**row, "MAE": 2.0}}, reference="source_val")
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["split", "MAE"] and lines[-1].split()[0] == "target"
    assert lines[-1].split()[-1] == "2.00"


# ------------------------------------------------------------------ bad input (issue #20)


def test_a_nan_prediction_makes_every_metric_nan(jitted):
    # Before: MAE etc. NaN but delta1..3 finite (the NaN pixel counted as a miss): a mixed result.
    pred, gt = _hand_made()
    pred = pred.copy()
    selected = np.argwhere(gt > 0)[5]
    pred[tuple(selected)] = np.nan
    mask = np.ones(gt.shape, bool)
    for legacy in (False, True):
        for m in (depth_metrics(pred, gt, legacy_unifuse_clamp=legacy), jitted[legacy](pred, gt, mask)):
            assert all(np.isnan(float(m[n])) for n in METRIC_NAMES), {n: float(m[n]) for n in METRIC_NAMES}
    batch = batch_depth_metrics(np.stack([pred, _hand_made(1)[0]]), np.stack([gt, _hand_made(1)[1]]))
    assert all(np.isnan(float(batch[n][0])) and np.isfinite(float(batch[n][1])) for n in METRIC_NAMES)
    agg = aggregate([batch])
    assert all(np.isnan(agg[n]) for n in METRIC_NAMES)
    # A NaN where nothing is selected (gt = 0 or outside valid) changes nothing.
    clean = depth_metrics(_hand_made()[0], gt)
    hole = tuple(np.argwhere(gt == 0)[0])
    p2 = _hand_made()[0].copy()
    p2[hole] = np.nan
    masked = depth_metrics(p2, gt)
    for n in METRIC_NAMES:
        assert float(masked[n]) == float(clean[n]), n
    valid = mask.copy()
    valid[tuple(selected)] = False
    p3 = _hand_made()[0].copy()
    p3[tuple(selected)] = np.nan
    assert all(np.isfinite(float(depth_metrics(p3, gt, valid=valid)[n])) for n in METRIC_NAMES)
