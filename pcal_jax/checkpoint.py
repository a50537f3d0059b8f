"""Checkpoints of the UNet: Flax variables + model config, msgpack, atomic, content-hashed.

A checkpoint is two files side by side::

    NAME.msgpack   flax.serialization.to_bytes({"format", "model_config", "variables"})
    NAME.json      metadata: format, model config, content_sha256 of NAME.msgpack, and
                   whatever the writer adds (data config hash, training config, metrics)

Both are written atomically (``pcal_jax.io``), the weights first: a crash between the two
writes leaves a JSON whose hash does not match, which ``load_checkpoint`` reports as
``CorruptFileError`` instead of loading a mismatched pair. Nothing is pickled.

Loading checks the stored arrays against the variable shapes of the requested (or stored)
``ModelConfig`` and fails with ``ArchitectureMismatchError`` naming the missing, unexpected
and mis-shaped keys.

Weights are finite: ``save_checkpoint`` refuses variables holding a NaN or inf, and
``load_checkpoint`` refuses a file holding one (``NonFiniteWeightsError``, a ValueError
naming the first bad leaf's path, in params-then-batch_stats order, and how many leaves
are bad), so a diverged run can neither be saved nor restored without a word.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Mapping, NamedTuple, Tuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from pcal_jax import io
from pcal_jax.model import MODEL_PRESETS, ModelConfig, UNet

__all__ = [
    "FORMAT",
    "Checkpoint",
    "ArchitectureMismatchError",
    "NonFiniteWeightsError",
    "save_checkpoint",
    "load_checkpoint",
    "read_metadata",
    "metadata_path",
    "expected_shapes",
    "check_architecture",
    "assets_dir",
    "default_checkpoint_path",
]

FORMAT = "pcal_jax.checkpoint/1"
_COLLECTIONS = ("params", "batch_stats")


class ArchitectureMismatchError(ValueError):
    """The stored variables do not have the keys/shapes of the requested architecture."""


class NonFiniteWeightsError(ValueError):
    """Variables (to save, or in a checkpoint file) hold NaN or infinite values."""


class Checkpoint(NamedTuple):
    """A loaded checkpoint: ``variables`` = {"params", "batch_stats"} of jax arrays."""

    variables: Dict[str, Any]
    config: ModelConfig
    metadata: Dict[str, Any]


def assets_dir() -> Path:
    """The package's data folder (``pcal_jax/assets``), where shipped checkpoints live."""
    return Path(__file__).resolve().parent / "assets"


def default_checkpoint_path(preset: str = "default") -> Path:
    """Path of the shipped source checkpoint of a model preset (may not exist)."""
    if preset not in MODEL_PRESETS:
        raise KeyError(f"unknown model preset {preset!r}; choose from {sorted(MODEL_PRESETS)}")
    return assets_dir() / f"source_{preset}.msgpack"


def metadata_path(path: str | Path) -> Path:
    """The JSON beside a checkpoint file."""
    return Path(path).with_suffix(".json")


def expected_shapes(config: ModelConfig) -> Dict[str, Tuple[Tuple[int, ...], str]]:
    """'collection/path/leaf' -> (shape, dtype) of the UNet's variables (traced, not computed)."""
    model = UNet(config)
    size = config.size_multiple
    tree = jax.eval_shape(
        lambda: model.init(jax.random.key(0), jnp.zeros((1, size, size, 3), jnp.float32), train=False))
    tree = {c: tree[c] for c in _COLLECTIONS}
    return {k: (tuple(v.shape), str(v.dtype)) for k, v in _flatten(tree).items()}


def _flatten(tree: Mapping[str, Any]) -> Dict[str, Any]:
    return {"/".join(k): v for k, v in flax.traverse_util.flatten_dict(flax.core.unfreeze(tree)).items()}


def check_architecture(variables: Mapping[str, Any], config: ModelConfig, *, source: str = "variables") -> None:
    """Raise ``ArchitectureMismatchError`` unless ``variables`` fit ``config`` exactly.

    The message names the missing keys, the unexpected keys and every shape/dtype mismatch
    (params first; at most 40 of each, then a count).
    """
    expected = expected_shapes(config)
    got = {k: (tuple(np.shape(v)), str(v.dtype if hasattr(v, "dtype") else np.asarray(v).dtype))
           for k, v in _flatten(variables).items()}
    order = lambda k: (not k.startswith("params/"), k)  # noqa: E731 - params are what a reader looks for
    missing = sorted(set(expected) - set(got), key=order)
    unexpected = sorted(set(got) - set(expected), key=order)
    wrong = [f"{k}: stored {got[k][0]} {got[k][1]}, expected {expected[k][0]} {expected[k][1]}"
             for k in sorted(set(expected) & set(got), key=order) if got[k] != expected[k]]
    if not (missing or unexpected or wrong):
        return

    def listing(title, items):
        shown = items[:40] + ([f"... and {len(items) - 40} more"] if len(items) > 40 else [])
        return [f"  {title} ({len(items)}):"] + [f"    {s}" for s in shown] if items else []

    lines = [f"{source} do not match the architecture of ModelConfig(features={config.features}, "
             f"bottleneck={config.bottleneck}, convs_per_block={config.convs_per_block}, "
             f"bottleneck_blocks={config.bottleneck_blocks}):"]
    lines += listing("missing keys", missing) + listing("unexpected keys", unexpected) + listing("shape/dtype mismatches", wrong)
    raise ArchitectureMismatchError("\n".join(lines))


def _check_finite_weights(variables: Mapping[str, Any], *, source: str) -> None:
    """Raise ``NonFiniteWeightsError`` naming the first leaf (params first) with a NaN/inf."""
    bad = []
    for collection in _COLLECTIONS:
        for key, leaf in _flatten({collection: variables[collection]}).items():
            values = np.asarray(leaf)
            if np.issubdtype(values.dtype, np.inexact) and not np.isfinite(values).all():
                bad.append((key, values))
    if not bad:
        return
    key, values = bad[0]
    nan, inf = int(np.isnan(values).sum()), int(np.isinf(values).sum())
    first = tuple(int(i) for i in np.argwhere(~np.isfinite(values))[0])
    others = ""
    if len(bad) > 1:
        names = [k for k, _ in bad[1:4]] + (["..."] if len(bad) > 4 else [])
        others = f"; {len(bad) - 1} more non-finite leaves ({', '.join(names)})"
    raise NonFiniteWeightsError(
        f"{source} hold non-finite weights: {key} {values.shape} {values.dtype} has {nan} NaN and {inf} inf "
        f"of {values.size} values (first at index {first}){others}"
    )


def save_checkpoint(path: str | Path, variables: Mapping[str, Any], config: ModelConfig, *,
                    metadata: Mapping[str, Any] | None = None) -> Dict[str, Any]:
    """Write ``variables`` (``{"params", "batch_stats"}``) and ``config`` to ``path`` + JSON.

    Args:
      path: the ``.msgpack`` file to write; the metadata goes to ``metadata_path(path)``.
      variables: Flax variables of a ``UNet(config)`` (other collections are refused).
      config: the model config; checked against the variables before anything is written.
      metadata: extra JSON-serialisable fields for the JSON (e.g. training config, metrics).

    Returns:
      The metadata dict written, including ``content_sha256`` and ``size_bytes``.

    Raises:
      NonFiniteWeightsError: a variable holds NaN or inf (named; nothing is written).
    """
    path = Path(path)
    if path.suffix != ".msgpack":
        raise ValueError(f"checkpoint path must end in .msgpack, got {path}")
    if not isinstance(config, ModelConfig):
        raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
    variables = flax.core.unfreeze(variables)
    extra = sorted(set(variables) - set(_COLLECTIONS))
    if extra or any(c not in variables for c in _COLLECTIONS):
        raise ValueError(f"variables must have exactly the collections {_COLLECTIONS}, got {sorted(variables)}")
    check_architecture(variables, config, source="variables to save")
    arrays = jax.tree_util.tree_map(np.asarray, {c: variables[c] for c in _COLLECTIONS})
    _check_finite_weights(arrays, source="variables to save")
    config_json = json.dumps(config.to_dict(), sort_keys=True)
    payload = serialization.to_bytes({"format": FORMAT, "model_config": config_json, "variables": arrays})
    meta = dict(metadata or {})
    reserved = {"format", "model_config", "model_config_hash", "content_sha256", "size_bytes", "file"}
    clash = sorted(reserved & set(meta))
    if clash:
        raise ValueError(f"metadata may not set the reserved fields {clash}")
    meta.update(
        format=FORMAT,
        file=path.name,
        model_config=config.to_dict(),
        model_config_hash=io.config_hash(config.to_dict()),
        content_sha256=io.sha256_bytes(payload),
        size_bytes=len(payload),
    )
    io.atomic_write_bytes(path, payload)
    io.atomic_write_json(metadata_path(path), meta)
    return meta


def read_metadata(path: str | Path) -> Dict[str, Any]:
    """The JSON beside a checkpoint (cheap: the weights are not read)."""
    meta_file = metadata_path(path)
    if not meta_file.exists():
        raise FileNotFoundError(f"no checkpoint metadata {meta_file} (written beside {Path(path).name})")
    try:
        return json.loads(meta_file.read_text())
    except json.JSONDecodeError as error:
        raise io.CorruptFileError(f"{meta_file} is not valid JSON ({error})") from error


def load_checkpoint(path: str | Path, *, config: ModelConfig | None = None) -> Checkpoint:
    """Read a checkpoint, verify its hash and architecture.

    Args:
      path: the ``.msgpack`` file.
      config: the architecture the caller needs; ``None`` uses the stored config.

    Raises:
      FileNotFoundError: no checkpoint or no metadata JSON beside it.
      CorruptFileError: hash mismatch, truncated or foreign file.
      ArchitectureMismatchError: the stored variables do not fit ``config`` (the message
        names the keys and shapes); also raised when the shapes fit but the stored config
        differs from ``config`` in other fields (named in the message).
      NonFiniteWeightsError: the file holds NaN or inf weights (the first bad leaf named).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    meta = read_metadata(path)
    data = path.read_bytes()
    if meta.get("content_sha256") != io.sha256_bytes(data):
        raise io.CorruptFileError(f"{path} does not match the content_sha256 in {metadata_path(path).name} "
                                  "(truncated, modified, or an interrupted write)")
    try:
        restored = serialization.msgpack_restore(data)
    except Exception as error:  # msgpack raises several unrelated types on bad input
        raise io.CorruptFileError(f"{path} is not a msgpack checkpoint ({error})") from error
    if not isinstance(restored, dict) or restored.get("format") != FORMAT:
        raise io.CorruptFileError(f"{path} is not a {FORMAT} file")
    stored_config = ModelConfig.from_dict(json.loads(restored["model_config"]))
    target = stored_config if config is None else config
    check_architecture(restored["variables"], target, source=f"checkpoint {path.name}")
    if config is not None and config != stored_config:
        a, b = stored_config.to_dict(), config.to_dict()
        diffs = [f"{k}: stored {a[k]!r}, requested {b[k]!r}" for k in a if a[k] != b[k]]
        raise ArchitectureMismatchError(f"checkpoint {path.name} was saved with another ModelConfig: " + "; ".join(diffs))
    _check_finite_weights(restored["variables"], source=f"checkpoint {path}")
    variables = jax.tree_util.tree_map(jnp.asarray, {c: restored["variables"][c] for c in _COLLECTIONS})
    return Checkpoint(variables=variables, config=stored_config, metadata=meta)
