"""Experiment entry points: ``python -m experiments.<name>`` (pretrain, sweep, bench, ...).

Scripts are thin: ``main`` parses flags and calls a testable function (``train``,
``run_sweep``, ...). Process-wide settings (the persistent compilation cache) are made in
the scripts, never in the ``pcal_jax`` library.
"""

import os
from pathlib import Path
from typing import Optional

REPO_ROOT = Path(__file__).resolve().parents[1]


def enable_compilation_cache(min_compile_time_s: Optional[float] = None) -> Path:
    """Turn on JAX's persistent compilation cache for this process; returns its folder.

    ``$PCAL_JAX_CACHE`` if set, else ``<repo>/.cache/jax`` (beside the data cache, whose own
    variable is ``$PCAL_CACHE``). Repeat runs then skip the XLA compiles that cost most of a
    short sweep on a 2-core CPU. The native kernels (``pcal_jax.native``) are cached beside
    them, in ``<repo>/.cache/native``, unless ``$PCAL_NATIVE_CACHE`` says otherwise.
    Programs that compile faster than ``min_compile_time_s`` are not written (None: JAX's own
    ``$JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` if set, else 1 s).
    """
    use_repo_native_cache()
    import jax  # lazy: every script imports this package first; bench sets XLA_FLAGS and sweep --dry-run stays jax-free

    cache = Path(os.environ.get("PCAL_JAX_CACHE", REPO_ROOT / ".cache" / "jax"))
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    if min_compile_time_s is None:
        text = os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
        try:
            min_compile_time_s = float(text)
        except ValueError:
            raise ValueError(f"$JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS must be a number of seconds, got {text!r}") from None
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    return cache


def use_repo_native_cache() -> None:
    """Build the native kernels (``pcal_jax.native``) into ``<repo>/.cache/native``, beside the
    other caches, unless ``$PCAL_NATIVE_CACHE`` names a folder (child processes inherit it)."""
    os.environ.setdefault("PCAL_NATIVE_CACHE", str(REPO_ROOT / ".cache" / "native"))
