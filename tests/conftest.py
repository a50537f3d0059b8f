"""Shared test setup: CPU only, fast compiles, no network.

Test shapes are tiny, so XLA's compile time dominates the suite: skip LLVM's expensive
passes (runtime speed is irrelevant at 16×32) and share compiled programs across tests
through JAX's persistent cache (identical computations built by different closures hit it).
Speed is measured by ``experiments.bench``, never here.

``--xla_cpu_use_fusion_emitters=false``: XLA:CPU's newer fusion emitters cost compile time
these shapes never win back (ours' step at 16×32: 24 s → 15 s to compile, the same loss to
the last digit; ``BENCHMARKS.md``, "Test suite").

``--xla_backend_optimization_level=1`` (LLVM's -O1, not -O3) for everything but the adaptation
steps, which keep the project's -O2 (``pcal_jax.adapt.step_compiler_options``: their compile
options win over these flags, so the tests compile the steps users run). The smoke network's
two-pass gradient compiles in 2.2 s instead of 3.0 s at -O2 (with the next flag). Not level 0:
it miscompiles chained bilinear sampling on this jaxlib (errors up to 0.85 on a [0, 1] image,
caught by the pseudo-label and photometric tests); level 1 passes every test here.

``--xla_cpu_max_isa=SSE4_2``: LLVM generates 128-bit code for the fused kernels, which is
cheaper to compile (the network's two-pass gradient 4.3 → 3.0 s, ours' smoke step 8.9 → 7.9 s)
and no slower that matters at these shapes; the convolutions are library calls either way.
Values agree with the AVX2 code to float rounding (ours' smoke loss 0.191306308 → 0.191306323).
Both flags together: the cold suite 813 → 682 worker-seconds (``BENCHMARKS.md``, "Test suite").

``--xla_cpu_parallel_codegen_split_count=1``: LLVM compiles each program as one module, not
split across threads. Two workers already keep both cores busy, so the split's threads only
competed and each part repeated LLVM's set-up: the cold suite 801 → 686 s of CPU, 7.2 → 6.2 min
(the same hour; a step compiles slower alone, 7.4 → 11.5 s, which is why the experiments keep
XLA's default).

``--xla_force_host_platform_device_count=2``: two CPU devices in every test process, so the
data-parallel step is tested in-process (``test_bench``) and its single-device program is the one
the other tests compile. A persistent-cache key includes the visible devices: with one device in
the suite and two in a child, the same step was compiled twice, and the child paid a JAX start-up
of its own. Everything else runs on the first device, as it would with one.

``PCAL_JAX_CACHE``: the experiments' own compilation cache (``experiments.enable_compilation_cache``,
called by every ``main`` and inherited by the sweeps the tests start as subprocesses) is the
tests' cache too, so a step compiled by one test is not compiled again by an experiment.
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_FLAGS", "--xla_llvm_disable_expensive_passes=true --xla_cpu_use_fusion_emitters=false "
                                   "--xla_backend_optimization_level=1 --xla_cpu_max_isa=SSE4_2 "
                                   "--xla_cpu_parallel_codegen_split_count=1")
if "xla_force_host_platform_device_count" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=2"
# The native kernels (pcal_jax.native) build into the repo's cache, not ~/.cache.
os.environ.setdefault("PCAL_NATIVE_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "native"))

import jax  # noqa: E402  (after the environment above)

_CACHE = Path(__file__).resolve().parents[1] / ".cache" / "jax-tests"
os.environ.setdefault("PCAL_JAX_CACHE", str(_CACHE))
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per available core, at most 4 (each holds a JAX runtime and its
    compiled programs; more workers than files that take long would only add start-up)."""
    return max(1, min(len(os.sched_getaffinity(0)), 4))
