"""Shared test setup: CPU only, fast compiles, no network.

Test shapes are tiny, so XLA's compile time dominates the suite: skip LLVM's expensive
passes (runtime speed is irrelevant at 16×32) and share compiled programs across tests
through JAX's persistent cache (identical computations built by different closures hit it).
Speed is measured by ``experiments.bench``, never here.

Not ``--xla_backend_optimization_level=0``: it miscompiles chained bilinear sampling on this
jaxlib (errors up to 0.85 on a [0, 1] image, caught by the pseudo-label and photometric tests).
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_llvm_disable_expensive_passes=true")
# The native kernels (pcal_jax.native) build into the repo's cache, not ~/.cache.
os.environ.setdefault("PCAL_NATIVE_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "native"))

import jax  # noqa: E402  (after the environment above)

_CACHE = Path(__file__).resolve().parents[1] / ".cache" / "jax-tests"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
