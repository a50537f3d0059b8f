"""Measuring inside a child: wall time, compile time, memory (RSS, XLA buffers) and output drift."""

from __future__ import annotations

import ctypes
import ctypes.util
import re
import resource
import time
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import lib


def block(tree):
    return jax.block_until_ready(tree)


def timed(fn: Callable, *args) -> float:
    start = time.perf_counter()
    block(fn(*args))
    return time.perf_counter() - start


def compile_jitted(jitted, *args, options: Optional[Mapping[str, Any]] = None) -> Tuple[Any, float]:
    """(compiled executable, lower + compile seconds); ``options``: XLA compiler options."""
    start = time.perf_counter()
    compiled = compile_lowered(jitted.lower(*args), options)
    return compiled, time.perf_counter() - start


def compile_lowered(lowered, options: Optional[Mapping[str, Any]]):
    return lowered.compile(compiler_options=dict(options)) if options else lowered.compile()


def step_options(spec: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    """The XLA options a bench step is compiled with: the project's defaults when ``spec`` is None."""
    return lib.step_compiler_options() if spec is None else dict(spec)


def median(xs: Sequence[float]) -> float:
    return float(np.median(np.asarray(xs, np.float64))) if len(xs) else float("nan")


def median_time(compiled, args: Sequence[Any], repeats: int) -> float:
    """Median seconds of ``repeats`` calls of ``compiled(*args)`` (the caller has run it once)."""
    return median([timed(compiled, *args) for _ in range(repeats)])


def interleaved_ab(programs: Mapping[str, Any], args: Sequence[Any], repeats: int) -> Dict[str, Any]:
    """Median seconds of each compiled program on ``args``, timed alternately, and how far the
    others' outputs are from the first's: {"<name>_s": ..., "rel_diff": max |Δ| / max |output|}."""
    outs = [jax.tree_util.tree_leaves(block(fn(*args))) for fn in programs.values()]
    scale = max(float(jnp.max(jnp.abs(a))) for a in outs[0])
    diff = max(float(jnp.max(jnp.abs(a - b))) for other in outs[1:] for a, b in zip(outs[0], other))
    times: Dict[str, List[float]] = {name: [] for name in programs}
    for _ in range(repeats):  # alternately: load drifts hit every program alike
        for name, fn in programs.items():
            times[name].append(timed(fn, *args))
    row = {f"{name}_s": median(ts) for name, ts in times.items()}
    row["rel_diff"] = diff / scale if scale > 0 else diff
    return row


def compare_outputs(a, b) -> Dict[str, float]:
    """Largest absolute and relative (to the leaf's max |value|) difference between two pytrees."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    if len(la) != len(lb):
        raise ValueError("pytrees differ in structure")
    abs_diff, rel_diff = 0.0, 0.0
    for x, y in zip(la, lb):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if x.shape != y.shape:
            raise ValueError(f"leaf shapes differ: {x.shape} vs {y.shape}")
        if x.size == 0:
            continue
        diff = float(np.max(np.abs(x - y)))
        abs_diff = max(abs_diff, diff)
        scale = float(np.max(np.abs(x)))
        rel_diff = max(rel_diff, diff / scale if scale > 0 else diff)
    return {"max_abs_diff": abs_diff, "max_rel_diff": rel_diff}


# ------------------------------------------------------------------------------ memory


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far (MB)."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
    return kb / 1024.0


def reset_peak_rss() -> bool:
    """Restart the kernel's high-water mark of this process's RSS (Linux ≥ 4.0); False if unsupported.

    A peak taken after compiling includes the compiler's transient memory; after this reset
    ``running_peak_rss_mb`` gives the peak of what runs from here on (``/proc/self/clear_refs``,
    value 5: clear the peak RSS only). ``peak_rss_mb`` (getrusage) follows the reset too on
    Linux, so read it first if the earlier peak is wanted.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return running_peak_rss_mb() is not None
    except OSError:
        return False


def release_freed_heap() -> bool:
    """Return the C heap's free pages to the OS (glibc ``malloc_trim``); False where unavailable.

    XLA's compiler frees gigabytes at the paper preset that glibc keeps mapped, so without
    this the RSS of a freshly compiled process counts the compiler's garbage as the step's.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        return False
    return True


def running_peak_rss_mb() -> Optional[float]:
    """The kernel's RSS high-water mark of this process (MB, ``VmHWM``): since the last
    ``reset_peak_rss``; None where ``/proc`` does not report it."""
    try:
        with open("/proc/self/status") as f:
            m = re.search(r"VmHWM:\s+(\d+) kB", f.read())
    except OSError:
        return None
    return int(m[1]) / 1024.0 if m else None


def xla_memory(compiled) -> Dict[str, float]:
    """XLA's buffer sizes of a compiled executable (MB): temporaries, arguments, outputs."""
    try:
        stats = compiled.memory_analysis()
    except Exception:  # some backends do not report it
        return {}
    if stats is None:
        return {}
    mb = lambda x: round(x / 2**20, 1)  # noqa: E731
    return {"temp_mb": mb(stats.temp_size_in_bytes), "args_mb": mb(stats.argument_size_in_bytes),
            "out_mb": mb(stats.output_size_in_bytes)}


def xla_flops(compiled) -> Optional[float]:
    """XLA's count of a compiled executable's floating-point operations (its cost analysis), or
    None where the backend does not report one."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # some backends do not report it
        return None
    if isinstance(cost, (list, tuple)):  # older jaxlibs: one dict per program
        cost = cost[0] if cost else None
    flops = (cost or {}).get("flops")
    return float(flops) if flops and flops > 0 else None


def device_peak_mb() -> Optional[float]:
    device = jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        return round(stats["peak_bytes_in_use"] / 2**20, 1)
    return None
