"""Import a Pano3D UNet state dict (PyTorch) into ``pcal_jax.model`` variables, and its CLI.

::

    python -m pcal_jax.convert IN.pth OUT.msgpack [--trust-pickle] [--preset paper]

The key mapping is one to one (``pcal_jax.model``'s docstring): for a PyTorch key
``a.b.c.leaf`` the Flax path is ``a/b/c`` and the leaf is renamed

=====================  ======================  =====================================
PyTorch                Flax                    conversion
=====================  ======================  =====================================
``conv.weight``        ``params/…/kernel``     OIHW -> HWIO (``transpose(2, 3, 1, 0)``)
``conv.bias``          ``params/…/bias``       as is
``bn.weight``          ``params/…/scale``      as is
``bn.bias``            ``params/…/bias``       as is
``bn.running_mean``    ``batch_stats/…/mean``  as is
``bn.running_var``     ``batch_stats/…/var``   as is (both frameworks normalise with it)
``bn.num_batches_tracked``  —                  dropped (a counter, not used in eval)
``down.down{f}.filter``     —                  checked to be the fixed blur
                                                ``[1,2,1]⊗[1,2,1]/16`` per channel, which
                                                ``model.antialiased_max_pool`` hard-codes
=====================  ======================  =====================================

The architecture (``ModelConfig``) is read off the shapes: encoder widths in order, convs
per level, bottleneck width and depth. When it equals a ``MODEL_PRESETS`` entry the preset
itself is used (Pano3D's release is the ``paper`` preset), so the result loads with
``load_checkpoint(path, config=MODEL_PRESETS[name])``.

Reading ``.pth`` files needs PyTorch (the optional ``torch`` extra). They are read with
``torch.load(weights_only=True)``, which cannot run code from the file. The official Pano3D
release is a *pickled nn.Module*, which only a full unpickle can read, and unpickling runs
code the file names: that happens only with ``trust_pickle=True`` (``--trust-pickle``).
The module's own classes (moai's or the authors') need not be installed: unknown classes
are unpickled as plain records and the parameters collected from their ``_parameters`` /
``_buffers`` / ``_modules``, the way ``nn.Module.state_dict`` walks them.
"""

from __future__ import annotations

import argparse
import collections
import os
import pickle
import re
import sys
import types
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from flax import traverse_util

from pcal_jax import io
from pcal_jax.checkpoint import ArchitectureMismatchError, check_architecture, save_checkpoint
from pcal_jax.model import MODEL_PRESETS, ModelConfig

__all__ = [
    "ConversionError",
    "BLUR_FILTER",
    "to_numpy_state_dict",
    "infer_config",
    "import_pano3d_state_dict",
    "load_torch_state_dict",
    "convert_file",
    "main",
]

# Pano3D's AntialiasedMaxPool2d(kernel_size=3) blur, per channel.
BLUR_FILTER = np.outer([1.0, 2.0, 1.0], [1.0, 2.0, 1.0]) / 16.0
_FILTER_TOLERANCE = 1e-6
_KNOWN_PREFIXES = ("module.", "model.", "net.")
_NESTED_KEYS = ("state_dict", "model_state_dict", "model")


class ConversionError(ValueError):
    """A state dict that is not a Pano3D UNet of a supported form (the message says what is off)."""


# --------------------------------------------------------------------------- state dict -> numpy


def _to_numpy(value: Any, key: str) -> np.ndarray:
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor, without importing torch
        value = value.detach().cpu()
        if str(value.dtype) == "torch.bfloat16":
            value = value.float()
        value = value.numpy()
    array = np.asarray(value)
    if array.dtype == object:
        raise ConversionError(f"state-dict entry {key!r} is not an array (got {type(value).__name__})")
    return array


def to_numpy_state_dict(state_dict: Mapping[str, Any]) -> Tuple[Dict[str, np.ndarray], str]:
    """NumPy copy of a state dict, with a wrapper prefix every key shares (``module.`` …) removed.

    Returns:
      ``(arrays, prefix)``: the arrays in the original key order, and the prefix removed ("" if none).
    """
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise ConversionError(f"expected a non-empty state dict (mapping of names to tensors), got {type(state_dict).__name__}")
    keys = [str(k) for k in state_dict]
    prefix = ""
    for candidate in _KNOWN_PREFIXES:
        if all(k.startswith(candidate) for k in keys):
            prefix = candidate
            break
    return {k[len(prefix):]: _to_numpy(v, k) for k, v in zip(keys, state_dict.values())}, prefix


# --------------------------------------------------------------------------- architecture


def _levels(arrays: Mapping[str, np.ndarray], kind: str) -> List[int]:
    """Widths of ``enc`` / ``dec`` levels in the order their keys first appear."""
    pattern = re.compile(rf"^{kind}\.{kind}_block(\d+)\.")
    seen: Dict[int, None] = {}
    for key in arrays:
        match = pattern.match(key)
        if match:
            seen.setdefault(int(match.group(1)), None)
    return list(seen)


def _blocks(arrays: Mapping[str, np.ndarray], prefix: str) -> int:
    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)\.conv\.weight$")
    indices = sorted(int(m.group(1)) for m in (pattern.match(k) for k in arrays) if m)
    if indices != list(range(len(indices))):
        raise ConversionError(f"conv blocks {prefix}N are not numbered 0..n-1 (found {indices})")
    return len(indices)


def infer_config(arrays: Mapping[str, np.ndarray]) -> Tuple[ModelConfig, Optional[str]]:
    """The ``ModelConfig`` of a Pano3D UNet state dict (NumPy, prefix removed) and the preset it equals.

    The encoder's level order is checked against the chain of input channels (3 -> f1 -> f2 ...).
    """
    features = _levels(arrays, "enc")
    if not features:
        raise ConversionError("no enc.enc_block{f}.* keys: this is not a Pano3D UNet state dict")
    convs = {f: _blocks(arrays, f"enc.enc_block{f}.enc{f}_") for f in features}
    convs.update({-f: _blocks(arrays, f"dec.dec_block{f}.dec{f}_") for f in features})
    counts = sorted(set(convs.values()))
    if len(counts) != 1 or counts[0] < 1:
        raise ConversionError(f"conv blocks per level differ ({convs}); pcal_jax.model supports one count for all levels")
    channels_in = 3
    for f in features:
        key = f"enc.enc_block{f}.enc{f}_0.conv.weight"
        shape = arrays[key].shape
        if len(shape) != 4 or shape[0] != f or shape[1] != channels_in:
            raise ConversionError(f"{key} has shape {shape}, expected ({f}, {channels_in}, 3, 3) in an encoder "
                                  f"of widths {features}")
        channels_in = f
    bottleneck_blocks = _blocks(arrays, "bottleneck.bottleneck")
    if bottleneck_blocks < 1:
        raise ConversionError("no bottleneck.bottleneck{i}.conv.weight keys")
    bottleneck = int(arrays["bottleneck.bottleneck0.conv.weight"].shape[0])
    try:
        config = ModelConfig(features=tuple(features), bottleneck=bottleneck, convs_per_block=counts[0],
                             bottleneck_blocks=bottleneck_blocks)
    except ValueError as error:
        raise ConversionError(f"the state dict's architecture is not one pcal_jax.model builds: {error}") from error
    architecture = lambda c: (c.features, c.bottleneck, c.convs_per_block, c.bottleneck_blocks)  # noqa: E731
    for name, preset in MODEL_PRESETS.items():
        if architecture(preset) == architecture(config) and (preset.bn_epsilon, preset.bn_momentum) == (
                config.bn_epsilon, config.bn_momentum):
            return preset, name
    return config, None


# --------------------------------------------------------------------------- import


def _check_filters(arrays: Mapping[str, np.ndarray], features: Sequence[int]) -> int:
    """Check every ``down.down{f}.filter`` buffer against the fixed blur; returns how many were checked."""
    checked = 0
    for f in features:
        key = f"down.down{f}.filter"
        if key not in arrays:
            continue
        value = arrays[key]
        if value.shape != (f, 1, 3, 3):
            raise ConversionError(f"{key} has shape {value.shape}, expected ({f}, 1, 3, 3) (the 3x3 blur of "
                                  "AntialiasedMaxPool2d(kernel_size=3))")
        error = float(np.abs(value.astype(np.float64) - BLUR_FILTER).max())
        if error > _FILTER_TOLERANCE:
            raise ConversionError(f"{key} is not the fixed blur [1,2,1]x[1,2,1]/16 (max deviation {error:.3g}); "
                                  "pcal_jax.model hard-codes that filter, so this network cannot be imported as is")
        checked += 1
    return checked


def _flax_path(key: str, array: np.ndarray) -> Tuple[Tuple[str, ...], np.ndarray]:
    parts = key.split(".")
    path, leaf = tuple(parts[:-1]), parts[-1]
    if leaf == "weight" and array.ndim == 4:
        return ("params", *path, "kernel"), np.transpose(array, (2, 3, 1, 0))  # OIHW -> HWIO
    renamed = {"weight": ("params", "scale"), "bias": ("params", "bias"),
               "running_mean": ("batch_stats", "mean"), "running_var": ("batch_stats", "var")}
    if leaf not in renamed:
        raise ConversionError(f"unexpected state-dict key {key!r} (leaf {leaf!r})")
    collection, name = renamed[leaf]
    if leaf == "weight" and array.ndim != 1:
        raise ConversionError(f"{key} has shape {array.shape}: expected a 4-D conv weight or a 1-D BatchNorm weight")
    return (collection, *path, name), array


def import_pano3d_state_dict(state_dict: Mapping[str, Any], *, config: Optional[ModelConfig] = None
                             ) -> Tuple[Dict[str, Any], ModelConfig, Dict[str, Any]]:
    """Pano3D UNet state dict -> ``({"params", "batch_stats"}, ModelConfig, report)``.

    Args:
      state_dict: PyTorch key -> tensor (torch tensors or NumPy arrays); a shared
        ``module.`` / ``model.`` prefix is removed.
      config: the architecture the caller expects; default: inferred (see :func:`infer_config`).

    Returns:
      NumPy float32 variables in the layout of ``pcal_jax.model.UNet(config)``, the config,
      and a report: ``preset`` (name or None), ``prefix`` removed, ``filters_checked``,
      ``dropped`` keys (``num_batches_tracked`` counters).

    Raises:
      ConversionError: unknown keys, a blur filter that is not the fixed one, or an
        architecture ``pcal_jax.model`` does not build.
      pcal_jax.checkpoint.ArchitectureMismatchError: missing keys or wrong shapes against
        ``config`` (the message lists them).
    """
    arrays, prefix = to_numpy_state_dict(state_dict)
    inferred, preset = infer_config(arrays)
    if config is not None and not isinstance(config, ModelConfig):
        raise TypeError(f"config must be a ModelConfig, got {type(config).__name__}")
    target = inferred if config is None else config
    # The blur buffers belong to the architecture the file holds (a mismatch with ``config``
    # is reported by check_architecture below, key by key).
    filters = _check_filters(arrays, inferred.features)
    flat: Dict[Tuple[str, ...], np.ndarray] = {}
    dropped, unexpected = [], []
    filter_keys = {f"down.down{f}.filter" for f in inferred.features}
    for key, array in arrays.items():
        if key.endswith(".num_batches_tracked"):
            dropped.append(key)
            continue
        if key in filter_keys:
            continue
        if not np.issubdtype(array.dtype, np.floating):
            unexpected.append(f"{key} ({array.dtype})")
            continue
        try:
            path, value = _flax_path(key, array)
        except ConversionError:
            unexpected.append(key)
            continue
        flat[path] = np.ascontiguousarray(value, dtype=np.float32)
    if unexpected:
        raise ConversionError(f"state dict has {len(unexpected)} keys that are not part of a Pano3D UNet: "
                              + ", ".join(unexpected[:20]) + (" ..." if len(unexpected) > 20 else ""))
    variables = traverse_util.unflatten_dict(flat)
    variables = {c: variables.get(c, {}) for c in ("params", "batch_stats")}
    check_architecture(variables, target, source="Pano3D state dict")
    report = {"preset": preset if config is None or config == inferred else None, "prefix": prefix,
              "filters_checked": filters, "dropped": dropped}
    return variables, target, report


# --------------------------------------------------------------------------- reading .pth files


class _Record:
    """Stand-in for a class that cannot be imported while unpickling: keeps the object's state."""

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = {**(state[0] or {}), **state[1]}  # (dict state, slot state)
        if isinstance(state, dict):
            self.__dict__.update(state)


class _PermissiveUnpickler(pickle.Unpickler):
    """Resolves classes normally and replaces the ones that cannot be imported by :class:`_Record`."""

    def find_class(self, module, name):
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return type(name, (_Record,), {"__module__": module, "__qualname__": name})


_PERMISSIVE_PICKLE = types.SimpleNamespace(__name__="pcal_jax.convert.permissive_pickle",
                                           Unpickler=_PermissiveUnpickler,
                                           load=lambda f, **kw: _PermissiveUnpickler(f, **kw).load())


def _module_state_dict(module: Any, prefix: str = "", out: Optional[dict] = None) -> dict:
    """``nn.Module.state_dict()`` of a real or stand-in module: parameters, persistent buffers, children."""
    out = collections.OrderedDict() if out is None else out
    state = getattr(module, "__dict__", {})
    non_persistent = state.get("_non_persistent_buffers_set", set())
    for name, value in (state.get("_parameters") or {}).items():
        if value is not None:
            out[prefix + name] = value
    for name, value in (state.get("_buffers") or {}).items():
        if value is not None and name not in non_persistent:
            out[prefix + name] = value
    for name, child in (state.get("_modules") or {}).items():
        if child is not None:
            _module_state_dict(child, f"{prefix}{name}.", out)
    return out


def _unwrap(obj: Any, path: Path) -> Mapping[str, Any]:
    """The state dict inside what ``torch.load`` returned (a dict of tensors, a wrapper dict, or a module)."""
    if hasattr(obj, "__dict__") and "_modules" in getattr(obj, "__dict__", {}):
        return _module_state_dict(obj)
    if isinstance(obj, Mapping):
        for key in _NESTED_KEYS:
            if key in obj:
                return _unwrap(obj[key], path)
        return obj
    raise ConversionError(f"{path} holds a {type(obj).__name__}, not a state dict or an nn.Module")


def _import_torch():
    """PyTorch (the optional ``torch`` extra), or an ImportError that says how to install it."""
    try:
        import torch  # lazy: the optional [torch] extra; the rest of the module works without it
    except ImportError as error:
        raise ImportError("reading .pth files needs PyTorch: pip install 'pcal_jax[torch]' (or torch)") from error
    return torch


def load_torch_state_dict(path: str | os.PathLike, *, trust_pickle: bool = False) -> Mapping[str, Any]:
    """Read a PyTorch checkpoint's state dict (tensors on the CPU).

    ``torch.load(weights_only=True)`` by default; a file that is a pickled object (such as
    the official Pano3D release, a whole ``nn.Module``) is refused with an error that says so,
    and read only with ``trust_pickle=True``.

    Raises:
      FileNotFoundError: no such file.
      ImportError: PyTorch is not installed.
      ConversionError: a pickled object without ``trust_pickle``, or no state dict inside.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such checkpoint: {path}")
    torch = _import_torch()
    if trust_pickle:
        obj = torch.load(path, map_location="cpu", weights_only=False, pickle_module=_PERMISSIVE_PICKLE)
    else:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as error:
            raise ConversionError(
                f"{path} is not a plain state dict: it is a pickled Python object (the official Pano3D release "
                "is a whole pickled nn.Module), and unpickling it runs code named in the file. If you trust the "
                f"file's source, rerun with --trust-pickle (trust_pickle=True). torch said: {str(error)[:300]}"
            ) from None
    return _unwrap(obj, path)


# --------------------------------------------------------------------------- file -> checkpoint


def convert_file(source: str | os.PathLike, destination: str | os.PathLike, *, trust_pickle: bool = False,
                 preset: Optional[str] = None) -> Dict[str, Any]:
    """Convert a Pano3D ``.pth`` into a ``pcal_jax.checkpoint`` (``destination`` + its JSON).

    Args:
      source: the PyTorch checkpoint.
      destination: the ``.msgpack`` to write.
      trust_pickle: allow full unpickling (needed for a pickled nn.Module).
      preset: a ``MODEL_PRESETS`` name the weights must fit (default: inferred).

    Returns:
      The metadata written beside the checkpoint.
    """
    config = None
    if preset is not None:
        if preset not in MODEL_PRESETS:
            raise ValueError(f"unknown model preset {preset!r}; choose from {sorted(MODEL_PRESETS)}")
        config = MODEL_PRESETS[preset]
    state_dict = load_torch_state_dict(source, trust_pickle=trust_pickle)  # a clear ImportError without torch
    variables, config, report = import_pano3d_state_dict(state_dict, config=config)
    metadata = {
        "source": {"file": Path(source).name, "sha256": io.sha256_file(source), "format": "pano3d-unet-state-dict",
                   "trust_pickle": bool(trust_pickle), "torch_version": _import_torch().__version__},
        "conversion": {**report, "dropped": len(report["dropped"])},
        "preset": preset if preset is not None else report["preset"],
    }
    return save_checkpoint(destination, variables, config, metadata=metadata)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pcal_jax.convert",
                                     description="Convert a Pano3D UNet PyTorch checkpoint into a pcal_jax checkpoint.")
    parser.add_argument("source", help="the PyTorch .pth (a state dict, or with --trust-pickle a pickled nn.Module)")
    parser.add_argument("destination", help="the .msgpack to write (its .json metadata goes beside it)")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="allow full unpickling, which runs code named in the file (needed for the official "
                             "Pano3D release, a pickled nn.Module); only for files from a source you trust")
    parser.add_argument("--preset", choices=sorted(MODEL_PRESETS), help="require the weights to fit this model preset")
    args = parser.parse_args(argv)
    try:
        meta = convert_file(args.source, args.destination, trust_pickle=args.trust_pickle, preset=args.preset)
    except (FileNotFoundError, ImportError, ConversionError, ArchitectureMismatchError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    cfg = meta["model_config"]
    print(f"wrote {args.destination}: features {cfg['features']}, bottleneck {cfg['bottleneck']}, preset "
          f"{meta.get('preset')}, {meta['conversion']['filters_checked']} blur filters checked, "
          f"sha256 {meta['content_sha256'][:12]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
