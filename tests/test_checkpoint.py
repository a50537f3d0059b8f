"""Checkpoints: bit-exact round trip, hash verification, clear architecture errors."""

from __future__ import annotations

import json

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax import io
from pcal_jax.checkpoint import (
    ArchitectureMismatchError,
    NonFiniteWeightsError,
    check_architecture,
    default_checkpoint_path,
    load_checkpoint,
    metadata_path,
    read_metadata,
    save_checkpoint,
)
from pcal_jax.model import MODEL_PRESETS, ModelConfig, init_variables, make_model

SMOKE = MODEL_PRESETS["smoke"]


@pytest.fixture(scope="module")
def smoke_variables():
    variables = init_variables(make_model(SMOKE), jax.random.key(0))
    # Non-trivial batch statistics and awkward float values (subnormal, -0.0, NaN-free extremes)
    # so that a bit-exact round trip is a real claim.
    stats = jax.tree_util.tree_map(lambda x: x + jnp.arange(x.size, dtype=x.dtype) * 1e-3 + 0.25, variables["batch_stats"])
    params = flax.core.unfreeze(variables["params"])
    params["pred"]["conv"]["bias"] = jnp.array([np.float32(1e-42)])  # subnormal
    params["enc"]["enc_block4"]["enc4_0"]["conv"]["bias"] = jnp.array([-0.0, 3.4e38, -1e-30, 1 / 3], jnp.float32)
    return {"params": params, "batch_stats": stats}


def _leaves(tree):
    return flax.traverse_util.flatten_dict(flax.core.unfreeze(tree))


def test_round_trip_is_bit_exact(tmp_path, smoke_variables):
    path = tmp_path / "ckpt.msgpack"
    meta = save_checkpoint(path, smoke_variables, SMOKE, metadata={"note": "test", "metrics": {"MAE": 0.5}})
    ckpt = load_checkpoint(path)
    assert ckpt.config == SMOKE
    a, b = _leaves(smoke_variables), _leaves(ckpt.variables)
    assert a.keys() == b.keys()
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), k  # bit-exact, including -0.0 and subnormals
    assert ckpt.metadata == meta == read_metadata(path)
    assert meta["content_sha256"] == io.sha256_file(path) and meta["size_bytes"] == path.stat().st_size
    assert meta["note"] == "test" and meta["metrics"] == {"MAE": 0.5}
    assert meta["model_config"] == SMOKE.to_dict()
    # saving again is deterministic: same bytes, same hash
    again = save_checkpoint(tmp_path / "again.msgpack", ckpt.variables, SMOKE)
    assert again["content_sha256"] == meta["content_sha256"]
    # the loaded variables drive the model
    depth = jax.jit(lambda v, x: make_model(SMOKE).apply(v, x, train=False))(ckpt.variables, jnp.full((1, 16, 32, 3), 0.5))
    assert depth.shape == (1, 16, 32)


def test_wrong_architecture_fails_naming_keys_and_shapes(tmp_path, smoke_variables):
    path = tmp_path / "smoke.msgpack"
    save_checkpoint(path, smoke_variables, SMOKE)
    wider = ModelConfig(features=(4, 16), bottleneck=32, resolution=(16, 32))
    with pytest.raises(ArchitectureMismatchError) as info:
        load_checkpoint(path, config=wider)
    text = str(info.value)
    assert "shape/dtype mismatches" in text
    assert "params/bottleneck/bottleneck0/conv/kernel: stored (3, 3, 8, 16) float32, expected (3, 3, 16, 32) float32" in text
    assert "missing keys" in text and "params/enc/enc_block16/enc16_0/conv/kernel" in text
    assert "unexpected keys" in text and "params/enc/enc_block8/enc8_0/conv/kernel" in text
    with pytest.raises(ArchitectureMismatchError, match="missing keys"):
        load_checkpoint(path, config=MODEL_PRESETS["default"])


def test_same_shapes_other_config_is_named(tmp_path, smoke_variables):
    path = tmp_path / "smoke.msgpack"
    save_checkpoint(path, smoke_variables, SMOKE)
    other = ModelConfig(**{**SMOKE.to_dict(), "features": SMOKE.features, "resolution": (16, 32), "bn_epsilon": 1e-3})
    with pytest.raises(ArchitectureMismatchError, match=r"bn_epsilon: stored 1e-05, requested 0.001"):
        load_checkpoint(path, config=other)


def test_save_refuses_mismatched_or_foreign_variables(tmp_path, smoke_variables):
    with pytest.raises(ArchitectureMismatchError, match="variables to save"):
        save_checkpoint(tmp_path / "x.msgpack", smoke_variables, MODEL_PRESETS["default"])
    with pytest.raises(ValueError, match="collections"):
        save_checkpoint(tmp_path / "x.msgpack", {"params": smoke_variables["params"]}, SMOKE)
    with pytest.raises(ValueError, match=".msgpack"):
        save_checkpoint(tmp_path / "x.pkl", smoke_variables, SMOKE)
    with pytest.raises(ValueError, match="reserved"):
        save_checkpoint(tmp_path / "x.msgpack", smoke_variables, SMOKE, metadata={"content_sha256": "0"})
    assert not (tmp_path / "x.msgpack").exists()


def test_corruption_and_missing_files_are_detected(tmp_path, smoke_variables):
    path = tmp_path / "c.msgpack"
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(path)
    save_checkpoint(path, smoke_variables, SMOKE)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit
    path.write_bytes(bytes(data))
    with pytest.raises(io.CorruptFileError, match="content_sha256"):
        load_checkpoint(path)
    path.write_bytes(bytes(data[: len(data) // 3]))  # truncated
    with pytest.raises(io.CorruptFileError):
        load_checkpoint(path)
    # a foreign msgpack with a matching hash is still refused
    from flax import serialization
    foreign = serialization.to_bytes({"weights": np.zeros(3)})
    path.write_bytes(foreign)
    meta = json.loads(metadata_path(path).read_text())
    meta["content_sha256"] = io.sha256_bytes(foreign)
    metadata_path(path).write_text(json.dumps(meta))
    with pytest.raises(io.CorruptFileError, match="not a pcal_jax.checkpoint"):
        load_checkpoint(path)
    metadata_path(path).unlink()
    with pytest.raises(FileNotFoundError, match="metadata"):
        load_checkpoint(path)


def test_check_architecture_accepts_the_model_own_variables(smoke_variables):
    check_architecture(smoke_variables, SMOKE)
    assert default_checkpoint_path("default").name == "source_default.msgpack"
    with pytest.raises(KeyError, match="unknown model preset"):
        default_checkpoint_path("nope")


# ------------------------------------------------------------------ bad input (issue #20)


def _poisoned(variables, value=np.nan):
    params = flax.core.unfreeze(variables["params"])
    kernel = np.array(params["pred"]["conv"]["kernel"])
    kernel.reshape(-1)[3] = value
    params["pred"]["conv"]["kernel"] = jnp.asarray(kernel)
    return {"params": params, "batch_stats": variables["batch_stats"]}


@pytest.mark.parametrize("value, counts", [(np.nan, "1 NaN and 0 inf"), (np.inf, "0 NaN and 1 inf")])
def test_save_refuses_non_finite_weights(tmp_path, smoke_variables, value, counts):
    bad = _poisoned(smoke_variables, value)
    path = tmp_path / "nan.msgpack"
    with pytest.raises(NonFiniteWeightsError, match=rf"variables to save hold non-finite weights: params/pred/conv/kernel .* has {counts}"):
        save_checkpoint(path, bad, SMOKE)
    assert issubclass(NonFiniteWeightsError, ValueError)
    assert not path.exists() and not metadata_path(path).exists()
    # Several bad leaves: the first (params first) is named, the others counted.
    stats = jax.tree_util.tree_map(lambda x: jnp.full_like(x, np.nan), bad["batch_stats"])
    with pytest.raises(ValueError, match=r"params/pred/conv/kernel .*; \d+ more non-finite leaves \(batch_stats/"):
        save_checkpoint(path, {"params": bad["params"], "batch_stats": stats}, SMOKE)


def test_load_refuses_a_file_with_non_finite_weights(tmp_path, smoke_variables):
    # Write a NaN checkpoint past save_checkpoint's check: the module's own msgpack layer,
    # with a matching content hash, so only the weight check can catch it.
    from flax import serialization

    path = tmp_path / "nan.msgpack"
    save_checkpoint(path, smoke_variables, SMOKE)
    restored = serialization.msgpack_restore(path.read_bytes())
    kernel = np.array(restored["variables"]["params"]["pred"]["conv"]["kernel"])
    kernel.reshape(-1)[0] = np.nan
    restored["variables"]["params"]["pred"]["conv"]["kernel"] = kernel
    payload = serialization.to_bytes(restored)
    path.write_bytes(payload)
    meta = json.loads(metadata_path(path).read_text())
    meta["content_sha256"] = io.sha256_bytes(payload)
    metadata_path(path).write_text(json.dumps(meta))
    with pytest.raises(NonFiniteWeightsError, match=r"checkpoint .*nan.msgpack hold non-finite weights: params/pred/conv/kernel .* has 1 NaN"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match="non-finite"):
        load_checkpoint(path, config=SMOKE)
