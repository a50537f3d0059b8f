"""Pretraining: loss, augmentation, an honest learning test, resuming, the run's outputs."""

from __future__ import annotations

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import pretrain as P
from pcal_jax import checkpoint as ckpt_lib
from pcal_jax.data import DATA_PRESETS, source_data_hash
from pcal_jax.model import MODEL_PRESETS
from pcal_jax.shifts import SHIFTS

SMOKE = P.PRETRAIN_PRESETS["smoke"]


@pytest.fixture(scope="module")
def smoke_splits():
    """The smoke benchmark (32 x 64), from the on-disk cache (rendered once, ~10 s)."""
    from pcal_jax.data import DATA_PRESETS, load_splits

    return load_splits(DATA_PRESETS["smoke"], progress=False)


@pytest.fixture(scope="module")
def trained(smoke_splits, tmp_path_factory):
    """One uninterrupted smoke pretraining run, shared by the tests."""
    workdir = tmp_path_factory.mktemp("full")
    variables, history = P.train(SMOKE, workdir, splits=smoke_splits, progress=False)
    return dict(variables=variables, history=history, workdir=workdir)


# ---------------------------------------------------------------- pure pieces

def test_depth_loss_hand_values():
    pred = jnp.array([[[1.0, 2.0, 5.0, 7.0]]])
    gt = jnp.array([[[1.5, 2.0, 3.0, 0.0]]])  # last pixel invalid: ignored
    assert float(P.depth_loss(pred, gt, kind="l1")) == pytest.approx((0.5 + 0.0 + 2.0) / 3)
    # BerHu: c = 0.2 * 2 = 0.4; 0.5 and 2.0 exceed c -> (e^2 + c^2) / 2c; 0 stays 0
    c = 0.4
    expected = ((0.25 + c * c) / (2 * c) + 0.0 + (4.0 + c * c) / (2 * c)) / 3
    assert float(P.depth_loss(pred, gt, kind="berhu")) == pytest.approx(expected, rel=1e-6)
    perfect = P.depth_loss(gt, gt, kind="berhu")
    assert float(perfect) == 0.0
    grad = jax.grad(lambda p: P.depth_loss(p, gt, kind="berhu"))(gt)  # c at its floor: finite
    assert bool(jnp.all(jnp.isfinite(grad)))
    assert float(P.depth_loss(pred, jnp.zeros_like(gt))) == 0.0  # no valid pixel: 0, not NaN
    with pytest.raises(ValueError, match="unknown loss"):
        P.depth_loss(pred, gt, kind="l2")


def test_augment_is_an_exact_roll_and_mirror_of_image_and_depth():
    rng = np.random.default_rng(0)
    image = rng.random((4, 8, 3)).astype(np.float32)
    depth = rng.random((4, 8)).astype(np.float32) + 1.0

    @jax.jit
    @chex.assert_max_traces(n=1)
    def aug(key):
        return P.augment(jnp.asarray(image), jnp.asarray(depth), key)

    seen = set()
    for seed in range(24):
        out_image, out_depth = map(np.asarray, aug(jax.random.key(seed)))
        def transform(x, k, f):  # roll by k columns, then mirror if f
            rolled = np.roll(x, k, axis=1)
            return rolled[:, ::-1] if f else rolled

        matches = [(k, f) for k in range(8) for f in (False, True) if np.array_equal(out_image, transform(image, k, f))]
        assert len(matches) == 1, "augmented image is not a roll (and mirror) of the input"
        k, f = matches[0]
        np.testing.assert_array_equal(out_depth, transform(depth, k, f))  # same transform, no resampling
        seen.add(f)
    assert seen == {False, True}
    chex.clear_trace_counter()


def test_color_jitter_factors_stay_in_range_and_zero_strength_is_identity():
    rng = np.random.default_rng(1)
    image = jnp.asarray(rng.random((4, 8, 3)), jnp.float32)
    jitter = jax.jit(P.color_jitter, static_argnums=2)
    np.testing.assert_allclose(np.asarray(jitter(image, jax.random.key(0), 0.0)), np.asarray(image), atol=1e-6)
    # A uniform grey image: contrast and saturation keep it; brightness b and gains g_c give
    # 0.5 · b · g_c per channel, each factor in [0.8, 1.2].
    grey = jnp.full((4, 8, 3), 0.5, jnp.float32)
    outs = np.stack([np.asarray(jitter(grey, jax.random.key(s), 0.2)) for s in range(16)])
    assert np.allclose(outs, outs[:, :1, :1, :], atol=1e-6)  # still uniform
    per_channel = outs[:, 0, 0, :]
    assert per_channel.min() >= 0.5 * 0.8 * 0.8 - 1e-6 and per_channel.max() <= 0.5 * 1.2 * 1.2 + 1e-6
    assert np.ptp(per_channel[:, 0]) > 0.05 and np.abs(per_channel[:, 0] - per_channel[:, 1]).max() > 0.01
    # Contrast: a two-level image keeps its mean grey and scales the gap by a factor in range.
    two = jnp.concatenate([jnp.full((2, 8, 3), 0.3), jnp.full((2, 8, 3), 0.7)]).astype(jnp.float32)
    out = np.asarray(jitter(two, jax.random.key(3), 0.2))
    assert 0.0 <= out.min() and out.max() <= 1.0 and out[:2].mean() < out[2:].mean()
    with pytest.raises(ValueError, match="color_jitter"):
        P.TrainConfig(color_jitter=1.5)


def test_batch_indices_are_epoch_permutations_and_pure():
    n, b = 10, 3
    first_epoch = np.concatenate([P._batch_indices(n, b, 0, s) for s in range(3)])
    assert len(set(first_epoch.tolist())) == 9  # no repeats within an epoch
    np.testing.assert_array_equal(P._batch_indices(n, b, 0, 4), P._batch_indices(n, b, 0, 4))
    assert not np.array_equal(P._batch_indices(n, b, 0, 0), P._batch_indices(n, b, 1, 0))


def test_config_validation():
    with pytest.raises(ValueError, match="loss"):
        P.TrainConfig(loss="mse")
    with pytest.raises(ValueError, match="model"):
        P.TrainConfig(model="giant")
    with pytest.raises(ValueError, match="warmup"):
        P.TrainConfig(steps=10, warmup_steps=10)
    args = P.parse_args(["--preset", "smoke", "--steps", "3", "--out", "/tmp/x"])
    assert args.config == dataclasses.replace(SMOKE, steps=3, warmup_steps=0)
    assert str(args.out) == "/tmp/x" and args.progress and not args.ship


# ---------------------------------------------------------------- learning

def test_pretraining_reduces_loss_and_error(trained, smoke_splits):
    history = trained["history"]
    losses = [r["loss"] for r in history if r["kind"] == "train"]
    assert len(losses) == SMOKE.steps // SMOKE.log_every
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses
    # The network fits its training images: MAE in eval mode well below that at initialisation.
    from pcal_jax.model import init_variables, make_model

    cfg = MODEL_PRESETS[SMOKE.model]
    source = smoke_splits["source_train"]
    init = init_variables(make_model(cfg), jax.random.key(SMOKE.seed))
    before = P.evaluate(cfg, init, source.images, source.depths, batch_size=SMOKE.eval_batch_size)
    after = P.evaluate(cfg, trained["variables"], source.images, source.depths, batch_size=SMOKE.eval_batch_size)
    assert after["num_images"] == len(source)
    # 60 steps take it to 0.72-0.76 of the initial MAE depending on XLA's fusion choices (the
    # float order of the sums); an untrained network stays at 1.
    assert after["MAE"] < 0.8 * before["MAE"], (before["MAE"], after["MAE"])
    evals = [r for r in history if r["kind"] == "eval"]
    assert [r["step"] for r in evals] == [30, 60] and all(r["split"] == "source_val" for r in evals)


def test_resumed_run_is_bit_identical_to_uninterrupted(trained, smoke_splits, tmp_path):
    first, _ = P.train(SMOKE, tmp_path, splits=smoke_splits, progress=False, stop_at=23)
    state = json.loads((tmp_path / "state.json").read_text())
    assert state["step"] == 23
    resumed, history = P.train(SMOKE, tmp_path, splits=smoke_splits, progress=False)
    a = jax.tree_util.tree_leaves(trained["variables"])
    b = jax.tree_util.tree_leaves(resumed)
    assert all(np.asarray(x).tobytes() == np.asarray(y).tobytes() for x, y in zip(a, b))
    assert [r["step"] for r in history] == [r["step"] for r in trained["history"]]
    # the latest checkpoint in the workdir is the final model
    ckpt = ckpt_lib.load_checkpoint(tmp_path / "latest.msgpack")
    assert ckpt.metadata["step"] == SMOKE.steps
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(ckpt.variables), b))


def test_run_writes_checkpoint_metadata_and_table(smoke_splits, tmp_path, capsys):
    meta = P.run(SMOKE, tmp_path, preset="smoke", progress=False)
    out = capsys.readouterr().out
    assert "source_val" in out and "MAE/ref" in out
    path = tmp_path / "source_smoke.msgpack"
    ckpt = ckpt_lib.load_checkpoint(path, config=MODEL_PRESETS["smoke"])
    saved = ckpt.metadata
    assert saved == meta
    assert saved["model_config"] == MODEL_PRESETS["smoke"].to_dict()
    assert saved["train_config"] == dataclasses.asdict(SMOKE)
    assert saved["source_data_hash"] == source_data_hash(DATA_PRESETS[SMOKE.data]) and saved["content_sha256"]
    assert set(saved["metrics"]) == {"source_val", *SHIFTS}
    for row in saved["metrics"].values():
        assert 0.0 <= row["delta1"] <= 1.0 and row["MAE"] > 0
    assert saved["metrics"]["dataset_shift"]["num_images"] == len(smoke_splits["target"])
    # the table's source_val row is the evaluation of the saved weights
    val = smoke_splits["source_val"]
    again = P.evaluate(ckpt.config, ckpt.variables, val.images, val.depths)
    assert again["MAE"] == pytest.approx(saved["metrics"]["source_val"]["MAE"], rel=1e-6)
    assert (tmp_path / "metrics.md").exists() and json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    # the sweep's loader takes this checkpoint as is (same configs), without retraining
    loaded = P.ensure_source_checkpoint("smoke", out_dir=tmp_path, progress=False)
    assert loaded.metadata["content_sha256"] == saved["content_sha256"]
    assert P._matches(saved, SMOKE) and not P._matches(saved, dataclasses.replace(SMOKE, steps=41))


def test_retargeting_keeps_the_network_and_refreshes_its_table(tmp_path, monkeypatch):
    """Other target rooms: the checkpoint still matches (its key is the source's) and
    ``refresh_table`` re-measures its table on the new targets, weights untouched; a checkpoint
    trained on another source is refused."""
    from pcal_jax.data import TargetSpec, load_splits

    meta = P.run(SMOKE, tmp_path, preset="smoke", progress=False)
    path = tmp_path / "source_smoke.msgpack"
    weights = path.read_bytes()
    smoke = DATA_PRESETS["smoke"]
    retargeted = dataclasses.replace(smoke, targets=(TargetSpec("omniscenes", (3, 1, 1), (3, 3)),))
    monkeypatch.setitem(P.DATA_PRESETS, "smoke", retargeted)
    assert P._matches(ckpt_lib.read_metadata(path), SMOKE)
    fresh = P.refresh_table("smoke", path, progress=False)
    assert path.read_bytes() == weights and fresh["content_sha256"] == meta["content_sha256"]
    assert fresh["metrics"]["dataset_shift"]["num_images"] == 9 != meta["metrics"]["dataset_shift"]["num_images"]
    assert fresh["metrics"]["source_val"] == pytest.approx(meta["metrics"]["source_val"])
    assert ckpt_lib.read_metadata(path)["metrics"] == fresh["metrics"]
    target = load_splits(retargeted, splits=("target",), progress=False)["target"]
    again = P.evaluate(MODEL_PRESETS["smoke"], ckpt_lib.load_checkpoint(path).variables, target.images, target.depths)
    assert again["MAE"] == pytest.approx(fresh["metrics"]["dataset_shift"]["MAE"], rel=1e-6)
    monkeypatch.setitem(P.DATA_PRESETS, "smoke", dataclasses.replace(smoke, views_per_scene=2))
    with pytest.raises(SystemExit, match="not trained on the current source"):
        P.refresh_table("smoke", path, progress=False)


def test_the_shipped_network_matches_its_preset_after_later_fields():
    """A field added to TrainConfig since the network was shipped (network_dtype) leaves the
    shipped checkpoint current at the field's old value, and makes it stale at any other."""
    meta = ckpt_lib.read_metadata(ckpt_lib.assets_dir() / "source_default.msgpack")
    config = P.PRETRAIN_PRESETS["default"]
    assert P._matches(meta, config)
    assert not P._matches(meta, dataclasses.replace(config, network_dtype="bfloat16"))
