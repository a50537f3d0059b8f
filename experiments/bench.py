"""``python -m experiments.bench``: how fast calibration runs, and why (writes BENCHMARKS.md).

Examples::

    python -m experiments.bench                                   # default preset, default sections
    python -m experiments.bench --preset paper                    # 256×512, full-width UNet (slow)
    python -m experiments.bench --sections step --methods ours,flip
    python -m experiments.bench --sections subsample,adapt,xla,torch,maxpool,ynn,remat   # opt-in studies
    python -m experiments.bench --preset paper --sections step \
        --xla-flags=--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED

Every measurement runs in a fresh child process (``--child``, internal): peak RSS is then the
measurement's own, XLA flags and the host device count can differ per measurement, and
nothing compiled by one measurement is reused by another (compile times are real: the
persistent compilation cache is never enabled here). The parent prints each table and
replaces its own blocks inside ``<!-- bench:begin -->`` … ``<!-- bench:end -->`` of
BENCHMARKS.md (atomically, ``pcal_jax.io``); blocks of other presets/sections and the rest of
the file are kept. Each block states the command that produced it and the load average
around it: the machine is shared, so compare ratios measured in one block, not absolute
seconds across blocks.

Sections (``--sections``, comma-separated; ``all`` = every one):

* ``step`` — per method: ``adapt_step`` median wall time per call and per augmented
  sample, compile time, peak RSS and XLA's buffer sizes; the network alone at the shapes
  the method needs (timed in the same process, interleaved with the steps); the method's
  *required network work* and the overhead ratio step / required. For ``ours`` also the
  stretch branch taken and not taken, and where the time goes (an XLA profile attributed
  to source files through the HLO's stack frames).
* ``knn`` — KD-free kNN (brute force, and the tile-pruned search against whole panoramas)
  and Chamfer + normal cost vs points per cloud (1 k … 16 k).
* ``scaling`` — ``ours`` step time vs batch size and vs N_aug (with a linear fit).
* ``devices`` — data-parallel ``jax.sharding`` over 1, 2, … devices (on CPU through
  ``--xla_force_host_platform_device_count``); the sharded step must equal the single-device one.
* ``subsample`` — accuracy of the M-point Chamfer/normal losses against the full-resolution
  value (the source network's real predictions, when its checkpoint is available).
* ``adapt`` — adapted MAE vs M (``ours``, online protocol on the target split).
* ``xla`` — the network under XLA CPU flags / bf16 / XLA's reduce-window max-pool, against the baseline.
* ``torch`` — a faithful PyTorch version of the same UNet (optional: skipped without torch).
* ``maxpool`` — the network's fwd+bwd with ``model.max_pool_3x3`` vs XLA's reduce-window max,
  interleaved in one process (what the shifted-slice pool saves).
* ``ynn`` — the network's fwd and fwd+bwd at the step's batch sizes compiled with XLA's default
  options vs ``adapt.step_compiler_options()`` (CPU: YNNPACK fusions off), interleaved.
* ``remat`` — the gradient of two network passes (ours' shape) with each pass under
  ``jax.checkpoint`` policies: XLA's temporary memory and time (what rematerialisation would save).

Required network work (what each method cannot avoid computing; B images, N_aug views):
``REQUIRED_WORK`` below, e.g. ours = one forward+backward on the B images, one on the B·N
views and the frozen reference's forwards on 2 stretched copies per image.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import gzip
import json
import math
import os
import platform
import re
import resource
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from experiments import REPO_ROOT as REPO, use_repo_native_cache

BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"
_BLOCK_RE = re.compile(r"<!-- bench:block (\S+) -->\n(.*?)<!-- bench:endblock -->\n?", re.S)
_RESULT_TAG = "BENCH_RESULT "

SECTIONS = ("step", "knn", "scaling", "devices", "subsample", "adapt", "xla", "torch", "maxpool", "ynn", "remat")
DEFAULT_SECTIONS = ("step", "knn", "scaling", "devices")

# ---------------------------------------------------------------------------------------
# Presets.
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BenchPreset:
    """What one ``--preset`` measures.

    model: a ``pcal_jax.model.MODEL_PRESETS`` name (its resolution is the panorama size).
    adapt: the ``AdaptConfig`` of the steps (batch, N_aug, M, kNN chunk).
    repeats: timed calls per measurement (the median is reported; the first call after the
      compile is never timed).
    methods: default ``--methods`` of the step section.
    knn_points / knn_clouds: points per cloud of the knn section, and clouds per call.
    subsample_points: M of the subsample and adapt sections.
    scaling_batches / scaling_views: the (B, N_aug) lines of the scaling section.
    devices: device counts of the devices section.
    network_batches: batch sizes of the xla section.
    torch_batches: batch sizes of the torch section.
    step_compiler_options: XLA options of the steps and of the network-alone programs they are
      compared with; None: the project's defaults (``adapt.step_compiler_options()``); the paper
      preset adds the memory-minimising scheduler (``adapt.MEMORY_OPTIMIZED_SCHEDULER`` — same
      values, ≈ 1.1 GB less XLA temp).
    """

    name: str
    model: str
    adapt: Any
    repeats: int
    methods: Tuple[str, ...]
    knn_points: Tuple[int, ...]
    knn_clouds: int
    subsample_points: Tuple[int, ...]
    scaling_batches: Tuple[int, ...]
    scaling_views: Tuple[int, ...]
    devices: Tuple[int, ...]
    network_batches: Tuple[int, ...]
    torch_batches: Tuple[int, ...]
    timeout_s: int
    # XLA options the steps are compiled with (``adapt.make_adapt_step(compiler_options=...)``),
    # as (name, value) pairs; None: the project's defaults; empty: XLA's own defaults.
    step_compiler_options: Optional[Tuple[Tuple[str, str], ...]] = None


ALL_METHODS = ("no_adaptation", "bn_stats", "tent", "flip", "mask", "photometric", "pseudo_label",
               "t2net", "crdoco", "feature_consistency", "gt_training", "ours")


def _bench_presets() -> Dict[str, BenchPreset]:
    from experiments.configs import get_config
    from pcal_jax.adapt import MEMORY_OPTIMIZED_SCHEDULER, step_compiler_options

    default_adapt = get_config("default").adapt
    # The issue's paper setting: batch 4, one synthetic view shared by Chamfer and normal
    # (the official step it is compared with), M = 4096 points per cloud.
    paper_adapt = get_config("paper").adapt.replace(num_views=1)
    smoke_adapt = get_config("smoke").adapt
    return {
        "smoke": BenchPreset("smoke", "smoke", smoke_adapt, repeats=2, methods=("ours", "flip"),
                             knn_points=(64, 128), knn_clouds=2, subsample_points=(64, 128),
                             scaling_batches=(1, 2), scaling_views=(1, 2), devices=(1, 2),
                             network_batches=(2,), torch_batches=(2,), timeout_s=600),
        "default": BenchPreset("default", "default", default_adapt, repeats=5, methods=ALL_METHODS,
                               knn_points=(1024, 2048, 4096, 8192, 16384), knn_clouds=10,
                               subsample_points=(256, 1024, 4096),
                               scaling_batches=(1, 2, 4), scaling_views=(2, 5, 10), devices=(1, 2),
                               network_batches=(4, 40), torch_batches=(4, 40), timeout_s=1200),
        "paper": BenchPreset("paper", "paper", paper_adapt, repeats=2, methods=("ours",),
                             knn_points=(1024, 4096, 16384), knn_clouds=4,
                             subsample_points=(1024, 4096, 16384),
                             scaling_batches=(1, 4), scaling_views=(1,), devices=(1, 2),
                             network_batches=(1,), torch_batches=(1, 4), timeout_s=3600,
                             step_compiler_options=tuple(step_compiler_options(MEMORY_OPTIMIZED_SCHEDULER).items())),
    }


# Network work each method cannot avoid, per step: (kind, batch) with kind "fwdbwd" (forward
# and backward w.r.t. the parameters), "fwd" (forward of the network being adapted, no
# gradient), "ref" (forward of the frozen reference network) or "fwd_train" (train-mode
# BatchNorm forward). Read off methods.py: a forward whose output only feeds a
# stop-gradient (targets, view synthesis) needs no backward; ours and tent differentiate
# both the image and the view predictions; the reference runs on 2 stretches per image.
def required_work(method: str, b: int, n: int, *, pseudo_label_rotations: int = 4,
                  stretch_taken: bool = True) -> List[Tuple[str, int]]:
    """[(kind, batch), ...] of the network evaluations ``method``'s step needs at batch b, N_aug n.

    ``stretch_taken=False``: a batch with no small or large scene, where ours/tent skip the
    stretch loss's reference forwards (``methods.ours_objective``'s cond).
    """
    if method in ("ours", "tent") and not stretch_taken:
        return [("fwdbwd", b), ("fwdbwd", b * n)]
    table = {
        "no_adaptation": [],
        "bn_stats": [("fwd_train", b)],
        "ours": [("fwdbwd", b), ("fwdbwd", b * n), ("ref", 2 * b)],
        "tent": [("fwdbwd", b), ("fwdbwd", b * n), ("ref", 2 * b)],
        "flip": [("fwdbwd", b), ("fwdbwd", b)],
        "mask": [("fwd", b), ("fwdbwd", b)],
        "photometric": [("fwd", b), ("fwdbwd", b * n)],
        "pseudo_label": [("fwdbwd", b), ("fwd", b * (pseudo_label_rotations - 1))],
        "t2net": [("fwdbwd", b), ("fwdbwd", b)],
        "crdoco": [("fwdbwd", b), ("fwdbwd", 2 * b)],
        "feature_consistency": [("fwdbwd", b), ("fwdbwd", 2 * b)],
        "gt_training": [("fwdbwd", b)],
    }
    if method not in table:
        raise KeyError(f"no required-work entry for method {method!r}")
    return table[method]


def augmented_samples(method: str, b: int, n: int) -> int:
    """Samples one step evaluates: B·(1 + N_aug) for the view-based methods, else B."""
    return b * (1 + n) if method in ("ours", "tent", "photometric") else b


# ---------------------------------------------------------------------------------------
# Inputs shared by the measurements.
# ---------------------------------------------------------------------------------------

# Predicted-depth bias of the random-init network (metres): the network then predicts ≈ this
# everywhere, which selects the stretch branch of ours (mean depth < δ1 = 1 m: a "small"
# scene) or not (between δ1 and δ2). The network's cost does not depend on the weights, but the
# losses' kNN does (its search ends sooner on smooth surfaces): steps are timed on the shipped
# source checkpoint where there is one (``step_network``).
BRANCH_BIAS = {"none": 1.75, "stretch": 0.5}
# The source checkpoint's depths are scaled by this for the stretch branch: its head is a ReLU
# of a 1×1 conv, so scaling that conv's kernel and bias scales every depth exactly — the same
# surfaces, at the scale of a small room (mean ≈ 0.85 m on the bench's target images).
STRETCH_DEPTH_SCALE = 0.5


def rendered_batch(num: int, height: int, width: int, *, style: str = "target", size: str = "medium",
                   seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """``num`` ray-cast panoramas of procedural scenes: images (num, H, W, 3), depths (num, H, W)."""
    from pcal_jax.data import make_scene, render_panorama, sample_camera_positions

    images, depths = [], []
    for i in range(num):
        scene = make_scene(seed + i, size=size, style=style)
        position = sample_camera_positions(scene, 1, seed=seed + i)[0]
        rgb, depth = render_panorama(scene, position, height=height, width=width)
        images.append(np.asarray(rgb, np.float32))
        depths.append(np.asarray(depth, np.float32))
    return np.stack(images), np.stack(depths)


def _with_prediction_conv(variables: Mapping[str, Any], change: Callable[[str, Any], Any]) -> dict:
    """``variables`` with each parameter of the depth head's 1×1 conv (``pred/conv``: kernel,
    bias) replaced by ``change(name, value)``; everything else shared, nothing mutated."""
    params = dict(variables["params"])
    pred = dict(params["pred"])
    pred["conv"] = {name: change(name, value) for name, value in pred["conv"].items()}
    params["pred"] = pred
    return {"params": params, "batch_stats": variables["batch_stats"]}


def network_variables(model, *, depth_bias: Optional[float] = None) -> dict:
    """Random-init variables (key 0) of ``model``, with the prediction bias set if given."""
    import jax
    import jax.numpy as jnp

    from pcal_jax.model import init_variables

    variables = init_variables(model, jax.random.PRNGKey(0))
    if depth_bias is None:
        return variables
    return _with_prediction_conv(
        variables, lambda name, value: jnp.full_like(value, depth_bias) if name == "bias" else value)


def step_batch(method, b: int, height: int, width: int) -> Dict[str, Any]:
    """A batch for ``method``'s step: rendered target images (+ what the method requires)."""
    import jax.numpy as jnp

    images, depths = rendered_batch(b, height, width, style="target", seed=100)
    batch = {"images": jnp.asarray(images), "weights": jnp.ones((b,), jnp.float32)}
    if "depths" in method.requires:
        batch["depths"] = jnp.asarray(depths)
    if "source_images" in method.requires:
        src_images, src_depths = rendered_batch(b, height, width, style="source", seed=200)
        batch["source_images"], batch["source_depths"] = jnp.asarray(src_images), jnp.asarray(src_depths)
    return batch


# ---------------------------------------------------------------------------------------
# Timing and memory helpers (child side).
# ---------------------------------------------------------------------------------------


def _block(tree):
    import jax

    return jax.block_until_ready(tree)


def _timed(fn: Callable, *args) -> float:
    start = time.perf_counter()
    _block(fn(*args))
    return time.perf_counter() - start


def _compile(jitted, *args, options: Optional[Mapping[str, Any]] = None) -> Tuple[Any, float]:
    """(compiled executable, lower + compile seconds); ``options``: XLA compiler options."""
    start = time.perf_counter()
    compiled = _compile_lowered(jitted.lower(*args), options)
    return compiled, time.perf_counter() - start


def _compile_lowered(lowered, options: Optional[Mapping[str, Any]]):
    return lowered.compile(compiler_options=dict(options)) if options else lowered.compile()


def _step_options(spec: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    """The XLA options a bench step is compiled with: the project's defaults when ``spec`` is None."""
    from pcal_jax import adapt

    return adapt.step_compiler_options() if spec is None else dict(spec)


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
    import ctypes
    import ctypes.util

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


def _xla_memory(compiled) -> Dict[str, float]:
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


def _device_peak_mb() -> Optional[float]:
    import jax

    stats = jax.devices()[0].memory_stats() if hasattr(jax.devices()[0], "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        return round(stats["peak_bytes_in_use"] / 2**20, 1)
    return None


def _median(xs: Sequence[float]) -> float:
    return float(np.median(np.asarray(xs, np.float64))) if len(xs) else float("nan")


# ---------------------------------------------------------------------------------------
# Where the time goes: an XLA profile attributed to source files.
# ---------------------------------------------------------------------------------------


def hlo_sources(hlo_text: str) -> Dict[str, List[Tuple[str, str]]]:
    """Map every HLO instruction name to its Python stack (innermost first) of (file, function).

    Parses the ``FileNames`` / ``FunctionNames`` / ``FileLocations`` / ``StackFrames`` tables
    of an optimised HLO module's text and each instruction's ``stack_frame_id``; a fusion or
    wrapped op without a frame of its own takes the frame of its called computation's root.
    Ops XLA made without one (a gradient's reduce-window, a copy) take their first operand's.
    Instructions with no frame at all get ``[("op_name:<op_name>", "")]``.
    """
    files: Dict[int, str] = {}
    funcs: Dict[int, str] = {}
    locs: Dict[int, Tuple[int, int]] = {}
    frames: Dict[int, Tuple[int, int]] = {}
    frame_of: Dict[str, Optional[int]] = {}
    op_names: Dict[str, str] = {}
    calls: Dict[str, List[str]] = {}
    operands: Dict[str, List[str]] = {}
    comp_frames: Dict[str, List[int]] = defaultdict(list)
    table, comp = None, None
    for raw in hlo_text.splitlines():
        line = raw.strip()
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            table = line
            continue
        if table is not None:
            if line and line[0].isdigit():
                index, rest = line.split(" ", 1)
                index = int(index)
                if table == "FileNames":
                    files[index] = rest.strip('"')
                elif table == "FunctionNames":
                    funcs[index] = rest.strip('"')
                elif table == "FileLocations":
                    m = re.search(r"file_name_id=(\d+) function_name_id=(\d+)", rest)
                    if m:
                        locs[index] = (int(m[1]), int(m[2]))
                else:
                    m = re.search(r"file_location_id=(\d+) parent_frame_id=(\d+)", rest)
                    if m:
                        frames[index] = (int(m[1]), int(m[2]))
                continue
            table = None
        header = re.match(r"(?:ENTRY )?%([\w.\-]+) \(.*\{$", line)
        if header and " = " not in line.split("(", 1)[0]:
            comp = header[1]
            continue
        m = re.match(r"(?:ROOT )?%([\w.\-]+) = ", line)
        if not m:
            continue
        name = m[1]
        fm = re.search(r"stack_frame_id=(\d+)", line)
        frame_of[name] = int(fm[1]) if fm else None
        om = re.search(r'op_name="([^"]*)"', line)
        op_names[name] = om[1] if om else ""
        calls[name] = re.findall(r"(?:calls|to_apply|body|condition)=%([\w.\-]+)", line)
        args = line.split(" = ", 1)[1]
        args = args[args.find("(") + 1:args.find(")")] if "(" in args else ""
        operands[name] = re.findall(r"%([\w.\-]+)", args)
        if comp is not None and fm:
            comp_frames[comp].append(int(fm[1]))

    def chain(frame: int) -> List[Tuple[str, str]]:
        out, seen = [], set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            loc, parent = frames[frame]
            file_id, func_id = locs.get(loc, (0, 0))
            out.append((files.get(file_id, ""), funcs.get(func_id, "")))
            frame = parent
        return out

    def own_frame(name: str) -> Optional[int]:
        if frame_of.get(name) is not None:
            return frame_of[name]
        return next((comp_frames[c][-1] for c in calls.get(name, []) if comp_frames.get(c)), None)

    result = {}
    for name in frame_of:
        frame = own_frame(name)
        if frame is None:  # XLA-made ops (e.g. a gradient's reduce-window): the producer's frame
            frame = next((f for f in map(own_frame, operands.get(name, [])) if f is not None), None)
        result[name] = chain(frame) if frame is not None else [("op_name:" + op_names.get(name, ""), "")]
    return result


def hlo_containers(hlo_text: str) -> set:
    """Names of control-flow instructions (while, conditional, call): their thunks only wrap
    the thunks of their bodies, which may run on other threads — counting them would count
    their bodies twice."""
    names = set()
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (.*)", line)
        if not m:
            continue
        rest = m[2]
        if rest.startswith("("):  # tuple-shaped result: skip to its closing parenthesis
            depth = 0
            for i, ch in enumerate(rest):
                depth += ch == "("
                depth -= ch == ")"
                if depth == 0:
                    rest = rest[i + 1:]
                    break
        else:
            rest = rest.split(" ", 1)[1] if " " in rest else ""
        opcode = rest.strip().split("(", 1)[0]
        if opcode in ("while", "conditional", "call"):
            names.add(m[1])
    return names


def categorize(stack: Sequence[Tuple[str, str]]) -> str:
    """The part of the step an instruction belongs to, from its source stack."""
    files = [f for f, _ in stack]
    funcs = [fn for _, fn in stack]
    if any(f.endswith("model.py") or "/flax/" in f or (f.startswith("op_name:") and "UNet" in f) for f in files):
        return "network (fwd + bwd)"
    if any("pcal_jax/native/" in f for f in files):  # the native grid search's custom call
        return "kNN search"
    if any(f.endswith("pointcloud.py") for f in files):
        if "_select_neighbours" in " ".join(funcs):
            return "kNN search"
        if "subsample" in funcs:
            return "point subsampling"
        return "normals, Chamfer, gathers"
    if any(f.endswith("warp.py") for f in files) or "make_views" in funcs or "_one_view" in funcs:
        return "synthetic views (splat, stretch)"
    if any(f.endswith("stretch.py") for f in files):
        return "synthetic views (splat, stretch)"
    if any("/optax/" in f for f in files):
        return "optimizer update"
    if any(f.endswith("losses.py") or f.endswith("methods.py") for f in files):
        return "losses (other)"
    if any(f.endswith("sphere.py") for f in files):
        return "geometry (sphere)"
    if any(f.endswith("adapt.py") for f in files):
        return "step bookkeeping (finite checks, select)"
    return "unattributed (no source info)"


def trace_exclusive_us(trace_dir: str, reps: int) -> Counter:
    """Exclusive (self) time per event name, µs per call, from a ``jax.profiler`` trace."""
    paths = list(Path(trace_dir).rglob("*.trace.json.gz"))
    if not paths:
        return Counter()
    with gzip.open(paths[0]) as f:
        events = [e for e in json.load(f)["traceEvents"] if e.get("ph") == "X"]
    by_thread = defaultdict(list)
    for e in events:
        by_thread[(e.get("pid"), e.get("tid"))].append(e)
    exclusive: Counter = Counter()
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack: List[dict] = []
        child: Dict[int, float] = defaultdict(float)
        for e in evs:
            while stack and stack[-1]["ts"] + stack[-1]["dur"] <= e["ts"]:
                stack.pop()
            if stack:
                child[id(stack[-1])] += e["dur"]
            stack.append(e)
        for e in evs:
            exclusive[e["name"]] += (e["dur"] - child[id(e)]) / reps
    return exclusive


def profile_breakdown(compiled, args, *, reps: int = 2) -> Dict[str, float]:
    """ms per call of each part of a compiled step (``categorize``), from an XLA CPU/GPU profile."""
    import jax

    text = compiled.as_text()
    sources, containers = hlo_sources(text), hlo_containers(text)
    tmp = tempfile.mkdtemp(prefix="bench-trace-")
    try:
        with jax.profiler.trace(tmp):
            for _ in range(reps):
                _block(compiled(*args))
        exclusive = trace_exclusive_us(tmp, reps)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    parts: Counter = Counter()
    for name, us in exclusive.items():
        if name in sources and name not in containers:
            parts[categorize(sources[name])] += us / 1e3
    return dict(parts)


# ---------------------------------------------------------------------------------------
# Network functions (child side).
# ---------------------------------------------------------------------------------------


def network_functions(model, variables, *, dtype: str = "float32"):
    """jit'd network evaluations keyed by kind: fwd / ref / fwd_train / fwdbwd (params, images) -> out.

    ``fwdbwd`` is the gradient of the summed prediction w.r.t. the parameters (eval-mode
    BatchNorm, as every method but bn_stats adapts); with ``dtype="bfloat16"`` parameters and
    images are cast inside (the gradient comes back in float32).
    """
    import jax
    import jax.numpy as jnp

    stats = variables["batch_stats"]
    low = jnp.dtype(dtype)

    def cast(tree):
        return jax.tree_util.tree_map(lambda a: a.astype(low), tree)

    def forward(params, images):
        if low != jnp.float32:
            out = model.apply({"params": cast(params), "batch_stats": cast(stats)}, images.astype(low), train=False)
            return out.astype(jnp.float32)
        return model.apply({"params": params, "batch_stats": stats}, images, train=False)

    def forward_train(params, images):
        out, new = model.apply({"params": params, "batch_stats": stats}, images, train=True, mutable=["batch_stats"])
        return out, new

    grad = jax.grad(lambda p, x: jnp.sum(forward(p, x)))
    fwd = jax.jit(forward)
    return {"fwd": fwd, "ref": fwd, "fwd_train": jax.jit(forward_train), "fwdbwd": jax.jit(grad)}


# ---------------------------------------------------------------------------------------
# Child tasks. Each returns a JSON-able dict; ``_child_main`` adds load and memory.
# ---------------------------------------------------------------------------------------


def _adapt_config(preset: BenchPreset, overrides: Mapping[str, Any]):
    return preset.adapt.replace(**dict(overrides)) if overrides else preset.adapt


def task_step(task: Mapping[str, Any]) -> Dict[str, Any]:
    """One method's adapt_step (per branch), its required network work, optionally a profile."""
    import jax
    import jax.numpy as jnp

    from pcal_jax import adapt
    from pcal_jax.methods import get_method
    from pcal_jax.model import make_model

    preset = _bench_presets()[task["preset"]]
    config = _adapt_config(preset, task.get("overrides", {}))
    method = get_method(task["method"])
    model = make_model(preset.model)
    height, width = model.config.resolution
    b, n = config.batch_size, config.num_views
    branches = tuple(task.get("branches", ("none",)))
    repeats = int(task.get("repeats", preset.repeats))
    batch = step_batch(method, b, height, width)
    key = jax.random.PRNGKey(0)
    # Branch states are made one at a time, so the first branch's stepping peak holds one state.
    networks = {}

    def branch_state(br):
        variables, networks[br] = step_network(model, preset.model, br)
        return adapt.init_state(method, variables, config)

    states = {branches[0]: branch_state(branches[0])}
    rss_setup = peak_rss_mb()

    options = _step_options(task.get("compiler_options", preset.step_compiler_options))
    step = adapt.make_adapt_step(method, model, config, compiler_options=options)
    first_state = states[branches[0]]
    compiled, compile_s = _compile(step, first_state, batch, key)
    out: Dict[str, Any] = {"method": method.name, "B": b, "N": n, "M": config.num_points,
                           "resolution": [height, width], "compile_s": compile_s, "compiler_options": options,
                           "xla_memory": _xla_memory(compiled), "rss_after_setup_mb": rss_setup,
                           "rss_after_compile_mb": peak_rss_mb()}
    logs = {}
    # Each branch's first call gets its own stepping peak (compiled program, states, batch, XLA's
    # buffers), without the compiler's transient peak, which ``rss_after_compile_mb`` keeps.
    release_freed_heap()  # the compiler's freed heap is not the step's memory
    running_peaks = {}
    for br in branches:  # the first call after a compile is never timed
        if br not in states:
            states[br] = branch_state(br)
        running = reset_peak_rss()
        updated, step_logs = _block(compiled(states[br], batch, key))
        if running:
            running_peaks[br] = running_peak_rss_mb()
        del updated
        logs[br] = {k: float(v) for k, v in step_logs.items()}
    out["logs"] = logs
    out["networks"] = networks
    # The step's own peaks (before any network-alone function is compiled or run here).
    out["step_peak_rss_mb"] = max([out["rss_after_compile_mb"], peak_rss_mb(), *running_peaks.values()])
    if running_peaks:
        out["step_running_peak_rss_mb"] = running_peaks

    work_by_branch = {
        br: required_work(method.name, b, n, pseudo_label_rotations=config.pseudo_label_rotations,
                          stretch_taken=logs[br].get("stretch_views", 0.0) > 0) if task.get("network", True) else []
        for br in branches
    }
    unique = sorted({item for work in work_by_branch.values() for item in work})
    nets = network_functions(model, {"params": first_state.params, "batch_stats": first_state.batch_stats})
    net_compiled, net_args = {}, {}
    rng = np.random.default_rng(0)
    for kind, nb in unique:
        images = jnp.asarray(rng.uniform(size=(nb, height, width, 3)).astype(np.float32))
        params = first_state.ref_params if kind == "ref" else first_state.params
        net_args[(kind, nb)] = (params, images)
        # The network alone is compiled as the step is: the overhead compares like with like.
        net_compiled[(kind, nb)], _ = _compile(nets[kind], params, images, options=options)
        _block(net_compiled[(kind, nb)](params, images))

    step_times: Dict[str, List[float]] = {br: [] for br in branches}
    net_times: Dict[Tuple[str, int], List[float]] = {k: [] for k in unique}
    for _ in range(repeats):  # interleaved: load drifts affect step and network alike
        for br in branches:
            step_times[br].append(_timed(compiled, states[br], batch, key))
        for k in unique:
            net_times[k].append(_timed(net_compiled[k], *net_args[k]))
    out["step_s"] = {br: step_times[br] for br in branches}
    out["step_median_s"] = {br: _median(step_times[br]) for br in branches}
    out["network_s"] = {f"{kind}@{nb}": _median(ts) for (kind, nb), ts in net_times.items()}
    out["required_work"] = {br: [f"{kind}@{nb}" for kind, nb in work] for br, work in work_by_branch.items()}
    out["required_s"] = {br: float(sum(_median(net_times[k]) for k in work)) if work else 0.0
                         for br, work in work_by_branch.items()}
    out["samples"] = augmented_samples(method.name, b, n)
    if task.get("profile"):
        br = branches[0]
        out["profile_ms"] = profile_breakdown(compiled, (states[br], batch, key), reps=1 if repeats <= 2 else 2)
    out["device_peak_mb"] = _device_peak_mb()
    return out


def task_knn(task: Mapping[str, Any]) -> Dict[str, Any]:
    """kNN and Chamfer + normal cost vs M points per cloud.

    Three measurements per M, each for ``clouds`` clouds per call (vmapped, as in a step):
    brute-force top-15 of M random queries among M random points (the search the losses
    used with subsampled references); top-15 of M queries among a whole panorama's points
    (H·W references, as the losses use them now), brute force and with the tile-pruned grid
    search; and ``losses.chamfer_normal_loss`` with M queries, value and gradient w.r.t. both
    depth maps. Panoramas are rendered at the preset's resolution, views forward-splatted.
    """
    import jax
    import jax.numpy as jnp

    from pcal_jax import losses, native, pointcloud, sphere, warp
    from pcal_jax.model import MODEL_PRESETS

    preset = _bench_presets()[task["preset"]]
    points = list(task.get("points", preset.knn_points))
    clouds = int(task.get("clouds", preset.knn_clouds))
    repeats = int(task.get("repeats", max(2, preset.repeats // 2)))
    cfg = preset.adapt
    k, chunk = cfg.num_neighbors, cfg.knn_chunk
    height, width = MODEL_PRESETS[preset.model].resolution
    images, depths = rendered_batch(1, height, width, seed=300)
    image, depth = jnp.asarray(images[0]), jnp.asarray(depths[0])
    keys = jax.random.split(jax.random.PRNGKey(1), clouds)
    poses = [warp.sample_relative_pose(key, max_translation=cfg.max_translation) for key in keys]
    rotation = jnp.stack([p[0] for p in poses])
    translation = jnp.stack([p[1] for p in poses])
    _, view_depth, view_valid = jax.jit(jax.vmap(lambda r, t: warp.synthesize_view(image, depth, r, t)))(
        rotation, translation)
    depth_b = jnp.broadcast_to(depth, view_depth.shape)
    dense = jax.vmap(lambda d: sphere.depth_to_points(d).reshape(-1, 3))(view_depth)
    dense_ok = (view_valid & (view_depth > 0)).reshape(clouds, -1)

    def measure(fn, *args):
        compiled, compile_s = _compile(jax.jit(fn), *args)
        _block(compiled(*args))
        return _median([_timed(compiled, *args) for _ in range(repeats)]), compile_s

    rows = []
    for m in points:
        row = {"M": m}
        xs = jax.random.normal(jax.random.PRNGKey(2), (clouds, m, 3))
        ys = jax.random.normal(jax.random.PRNGKey(3), (clouds, m, 3))
        row["knn_s"], _ = measure(jax.vmap(lambda q, r: pointcloud.knn(q, r, k, chunk=chunk)), xs, ys)
        if m <= height * width:
            queries = jax.vmap(lambda key, pts, ok: pointcloud.subsample(key, pts, ok, m)[0])(keys, dense, dense_ok)
            if m * height * width <= 2 ** 27:  # brute force against H·W points: memory and time grow as M·N
                row["dense_brute_s"], _ = measure(jax.vmap(
                    lambda q, r, v: pointcloud.knn(q, r, k, ref_valid=v, chunk=chunk)), queries, dense, dense_ok)
            def grid_search(q, r, v):
                return pointcloud.knn(q, r, k, ref_valid=v, chunk=chunk, ref_grid=(height, width))

            with native.disabled():  # traced here, inside the block: the XLA-ops search
                row["dense_grid_xla_s"], _ = measure(jax.vmap(grid_search), queries, dense, dense_ok)
            if native.enabled():
                row["dense_grid_s"], _ = measure(jax.vmap(grid_search), queries, dense, dense_ok)

            def loss(d, vd):
                c, nrm = jax.vmap(lambda key, a, bb, v, r, t: losses.chamfer_normal_loss(
                    key, a, bb, v, r, t, num_points=m, num_neighbors=k, max_sq_dist=cfg.max_sq_dist,
                    chunk=chunk))(keys, d, vd, view_valid, rotation, translation)
                return jnp.sum(c + nrm)

            row["chamfer_normal_fwdbwd_s"], row["compile_s"] = measure(
                jax.value_and_grad(loss, argnums=(0, 1)), depth_b, view_depth)
        rows.append(row)
    return {"clouds": clouds, "k": k, "chunk": chunk, "resolution": [height, width], "rows": rows}


def _source_network(model_preset: str):
    """(variables, description): the shipped source checkpoint if present, else random init."""
    from pcal_jax.model import make_model

    return step_network(make_model(model_preset), model_preset, "none")


def step_network(model, model_preset: str, branch: str) -> Tuple[dict, str]:
    """(variables, description) a step is timed with in ``branch`` ("none" or "stretch").

    The shipped source checkpoint of ``model_preset`` when there is one — what a sweep adapts,
    so the kNN searches the surfaces it really meets — with its depths scaled by
    ``STRETCH_DEPTH_SCALE`` for the stretch branch; else random init with ``BRANCH_BIAS``.
    """
    from pcal_jax import checkpoint as ckpt_lib
    from pcal_jax.model import MODEL_PRESETS

    path = ckpt_lib.assets_dir() / f"source_{model_preset}.msgpack"
    if not path.exists():
        return network_variables(model, depth_bias=BRANCH_BIAS[branch]), "random init (no checkpoint)"
    ckpt = ckpt_lib.load_checkpoint(path, config=MODEL_PRESETS[model_preset])
    variables = ckpt.variables
    text = f"source checkpoint {path.name} (sha256 {ckpt.metadata.get('content_sha256', '?')[:12]})"
    if branch == "stretch":
        variables = _with_prediction_conv(variables, lambda _, value: value * STRETCH_DEPTH_SCALE)
        text += f", depths × {STRETCH_DEPTH_SCALE} for the stretch branch"
    return variables, text


def _target_images(model_preset: str, num: int) -> Tuple[np.ndarray, np.ndarray, str]:
    """Target-split images at the model preset's resolution: the cached split if it matches, else rendered."""
    from pcal_jax.data import DATA_PRESETS, split_cache_path
    from pcal_jax.model import MODEL_PRESETS

    height, width = MODEL_PRESETS[model_preset].resolution
    for name, data in DATA_PRESETS.items():
        if (data.height, data.width) == (height, width) and split_cache_path(data, "target").exists():
            from pcal_jax.data import load_split

            split, _ = load_split(data, "target", progress=False)
            return split.images[:num], split.depths[:num], f"target split of data preset {name!r}"
    images, depths = rendered_batch(num, height, width, seed=400)
    return images, depths, "rendered target-style scenes"


def weighted_full_chamfer_normal(depth, view_depth, view_valid, rotation, translation, *, num_neighbors: int,
                                 max_sq_dist: float):
    """What the M-point Chamfer / normal losses estimate, evaluated on every pixel.

    The losses draw M query pixels of D̂ with probability ∝ cos(latitude) (solid angle), so
    as M grows they tend to the solid-angle-weighted mean over all pixels — not to the plain
    per-pixel mean that ``num_points = H·W`` computes (every pixel drawn once, poles
    over-weighted). Same formulas as ``losses.chamfer_normal_loss`` (dense references, the
    outlier cut, PCA normals from D̂'s full cloud), each query weighted by cos(latitude).
    Returns ``(chamfer (), normal ())``.
    """
    import jax.numpy as jnp

    from pcal_jax import losses, sphere

    # Every pixel of D̂ is a query, weighted by its solid angle; the losses' own per-view
    # terms and D̂-frame normals (one code path, so this reference follows any change of the loss).
    height, width = depth.shape
    _, lat = sphere.pixel_lonlat(height, width)
    points = sphere.depth_to_points(depth).reshape(-1, 3)
    ok = (depth > 0).reshape(-1)
    normals = losses._source_normals(points, ok, points, ok, num_neighbors=num_neighbors, chunk=1024,
                                     grid=(height, width))
    return losses._view_terms(points, ok, normals, None, depth, view_depth, view_valid, rotation, translation,
                              num_neighbors=num_neighbors, max_sq_dist=max_sq_dist, chunk=1024,
                              reference_points=None, scale_invariant=False, query_weights=jnp.cos(lat).reshape(-1))


def task_subsample(task: Mapping[str, Any]) -> Dict[str, Any]:
    """M-point Chamfer and normal losses against their full-resolution values, and their gradients.

    The network's real predictions (the shipped source checkpoint when present) on target
    images and on pose views of them. Values: mean ± std over subsampling keys. Gradients:
    w.r.t. the network's parameters (what adaptation follows), cosine to the full-resolution
    gradient — one key's, and the mean over the keys'.
    """
    import jax
    import jax.numpy as jnp

    from pcal_jax import adapt, losses
    from pcal_jax.model import make_model

    preset = _bench_presets()[task["preset"]]
    model = make_model(preset.model)
    height, width = model.config.resolution
    variables, source = _source_network(preset.model)
    images_np, _, data_source = _target_images(preset.model, int(task.get("images", 2)))
    images = jnp.asarray(images_np)
    cfg = preset.adapt.replace(num_views=int(task.get("views", 4)), delta_low=-1.0, delta_high=float("inf"))
    b, n = len(images), cfg.num_views
    seeds = int(task.get("seeds", 4))

    def predict(params, x):
        return model.apply({"params": params, "batch_stats": variables["batch_stats"]}, x, train=False)

    depth0 = jax.jit(predict)(variables["params"], images)
    views = jax.vmap(adapt.make_views, in_axes=(0, 0, 0, None))(
        jax.random.split(jax.random.PRNGKey(5), b), images, depth0, cfg)
    flat = lambda a: a.reshape((b * n,) + a.shape[2:])  # noqa: E731
    view_images, valid, rot, trans = flat(views.images), flat(views.valid), flat(views.rotation), flat(views.translation)

    def terms(params, loss_fn, keys):
        depth = predict(params, images)
        d_rep = jnp.repeat(depth[:, None], n, axis=1).reshape(b * n, height, width)
        vd = predict(params, view_images)
        c, nrm = jax.vmap(loss_fn)(keys, d_rep, vd, valid, rot, trans)
        return jnp.mean(c) + jnp.mean(nrm), (jnp.mean(c), jnp.mean(nrm))

    def flat_grad(g):
        return jnp.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(g)])

    full_fn = lambda _, d, v, va, r, t: weighted_full_chamfer_normal(  # noqa: E731
        d, v, va, r, t, num_neighbors=cfg.num_neighbors, max_sq_dist=cfg.max_sq_dist)
    no_keys = jax.random.split(jax.random.PRNGKey(0), b * n)
    (_, (ref_c, ref_n)), ref_g = jax.jit(jax.value_and_grad(lambda p: terms(p, full_fn, no_keys), has_aux=True))(
        variables["params"])
    ref_g = flat_grad(ref_g)
    cosine = lambda g: float(jnp.vdot(g, ref_g) / jnp.sqrt(jnp.vdot(g, g) * jnp.vdot(ref_g, ref_g)))  # noqa: E731
    full = height * width
    rows = []
    for m in list(task.get("points", preset.subsample_points)) + [full]:
        def sampled(params, key, m=m):
            fn = lambda k, d, v, va, r, t: losses.chamfer_normal_loss(  # noqa: E731
                k, d, v, va, r, t, num_points=m, num_neighbors=cfg.num_neighbors, max_sq_dist=cfg.max_sq_dist,
                chunk=cfg.knn_chunk)
            return terms(params, fn, jax.random.split(key, b * n))

        grad_fn = jax.jit(jax.value_and_grad(sampled, has_aux=True))
        cs, ns, cos, gsum = [], [], [], 0.0
        for s in range(seeds if m < full else 1):
            (_, (c, nrm)), g = grad_fn(variables["params"], jax.random.PRNGKey(10 + s))
            g = flat_grad(g)
            cs.append(float(c))
            ns.append(float(nrm))
            cos.append(cosine(g))
            gsum = gsum + g
        rows.append({"M": m, "chamfer_mean": float(np.mean(cs)), "chamfer_std": float(np.std(cs)),
                     "normal_mean": float(np.mean(ns)), "normal_std": float(np.std(ns)),
                     "grad_cosine": float(np.mean(cos)), "mean_grad_cosine": cosine(gsum)})
    return {"full_points": full, "chamfer_full": float(ref_c), "normal_full": float(ref_n), "rows": rows,
            "network": source, "data": data_source, "views": b * n, "seeds": seeds}


def task_adapt(task: Mapping[str, Any]) -> Dict[str, Any]:
    """ours, online protocol on the target split with M points per cloud: adapted MAE."""
    import jax.numpy as jnp

    from pcal_jax import adapt, metrics
    from pcal_jax.data import DATA_PRESETS, load_split
    from pcal_jax.methods import get_method
    from pcal_jax.model import make_model

    preset = _bench_presets()[task["preset"]]
    model = make_model(preset.model)
    variables, source = _source_network(preset.model)
    data = DATA_PRESETS[task.get("data", preset.model)]
    split, _ = load_split(data, "target", progress=False)
    if task.get("scenes"):
        keep = np.isin(split.scene_ids, split.scenes()[: int(task["scenes"])])
        split = split.subset(np.flatnonzero(keep))
    method = get_method("ours")
    config = preset.adapt.replace(num_points=int(task["M"]), knn_chunk=min(preset.adapt.knn_chunk, int(task["M"])))
    step = adapt.make_adapt_step(method, model, config)
    predict = adapt.make_predict(model)
    state0 = adapt.init_state(method, variables, config)
    start = time.perf_counter()
    result = adapt.run_protocol(step, predict, state0, split.images, split.scene_ids, adapt.PROTOCOLS["online"],
                                config, seed=0)
    wall = time.perf_counter() - start
    gts = split.depths[result.eval_indices]
    adapted = metrics.aggregate(metrics.batch_depth_metrics(result.predictions, gts))
    before = np.concatenate([np.asarray(predict(state0, jnp.asarray(split.images[i:i + config.batch_size])))
                             for i in range(0, len(split.images), config.batch_size)])
    source_scores = metrics.aggregate(metrics.batch_depth_metrics(before[result.eval_indices], gts))
    return {"M": int(task["M"]), "mae": adapted["MAE"], "mae_before": source_scores["MAE"],
            "delta1": adapted["delta1"], "steps": len(result.logs),
            "skipped": int(result.state.skipped), "wall_s": wall, "images": int(len(split.images)),
            "network": source, "data": f"target split of data preset {task.get('data', preset.model)!r}"}


def task_devices(task: Mapping[str, Any]) -> Dict[str, Any]:
    """ours' step on one device vs data-parallel over D devices (batch axis sharded)."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    from pcal_jax import adapt
    from pcal_jax.methods import get_method
    from pcal_jax.model import make_model

    preset = _bench_presets()[task["preset"]]
    config = _adapt_config(preset, task.get("overrides", {}))
    devices = jax.devices()
    d = int(task["devices"])
    if len(devices) < d:
        raise RuntimeError(f"{d} devices requested, {len(devices)} visible")
    if config.batch_size % d:
        raise ValueError(f"batch {config.batch_size} is not divisible by {d} devices")
    method = get_method(task.get("method", "ours"))
    model = make_model(preset.model)
    height, width = model.config.resolution
    batch = step_batch(method, config.batch_size, height, width)
    state = adapt.init_state(method, network_variables(model, depth_bias=BRANCH_BIAS["none"]), config)
    key = jax.random.PRNGKey(0)
    repeats = int(task.get("repeats", preset.repeats))
    step = adapt.make_adapt_step(method, model, config)

    single = jax.device_put((state, batch, key), devices[0])
    c_single, compile_single = _compile(step, *single)
    out_single = _block(c_single(*single))
    mesh = Mesh(np.asarray(devices[:d]), ("data",))
    replicated, sharded = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    args = (jax.device_put(state, replicated),
            {k: jax.device_put(v, sharded) for k, v in batch.items()},
            jax.device_put(key, replicated))
    c_multi, compile_multi = _compile(step, *args)
    out_multi = _block(c_multi(*args))
    t_single, t_multi = [], []
    for _ in range(repeats):
        t_single.append(_timed(c_single, *single))
        t_multi.append(_timed(c_multi, *args))
    return {"method": method.name, "devices": d, "B": config.batch_size, "N": config.num_views,
            "single_s": _median(t_single),
            "sharded_s": _median(t_multi), "compile_single_s": compile_single, "compile_sharded_s": compile_multi,
            **compare_outputs(out_single, out_multi), **compare_steps(out_single, out_multi, config.learning_rate),
            "platform": devices[0].platform}


def compare_steps(a, b, learning_rate: float) -> Dict[str, float]:
    """How two ``(state, logs)`` step outputs differ, on the scales that matter.

    loss_rel_diff: of the loss; grad_rel_diff: of Adam's first moment (after one step
    ``(1 − β₁) g``, i.e. the gradient) relative to the largest gradient entry; param_diff_lr:
    largest parameter difference in units of the learning rate. (Adam's first step moves
    every parameter by ≈ ±lr · g / (|g| + ε), so entries whose gradient is float noise near
    ε = 1e-8 move by a noisy fraction of lr: compare parameters on that scale, not relatively.)
    """
    import jax

    (sa, la), (sb, lb) = a, b
    loss_a, loss_b = float(la["loss"]), float(lb["loss"])
    mus_a = [np.asarray(x, np.float64) for p, x in jax.tree_util.tree_leaves_with_path(sa.opt_state)
             if ".mu" in jax.tree_util.keystr(p)]
    mus_b = [np.asarray(x, np.float64) for p, x in jax.tree_util.tree_leaves_with_path(sb.opt_state)
             if ".mu" in jax.tree_util.keystr(p)]
    scale = max((float(np.max(np.abs(m))) for m in mus_a if m.size), default=0.0)
    grad = max((float(np.max(np.abs(x - y))) for x, y in zip(mus_a, mus_b) if x.size), default=0.0)
    params = max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                 for x, y in zip(jax.tree_util.tree_leaves(sa.params), jax.tree_util.tree_leaves(sb.params)))
    return {"loss_rel_diff": abs(loss_a - loss_b) / max(abs(loss_a), 1e-30),
            "grad_rel_diff": grad / scale if scale > 0 else grad, "param_diff_lr": params / learning_rate}


def compare_outputs(a, b) -> Dict[str, float]:
    """Largest absolute and relative (to the leaf's max |value|) difference between two pytrees."""
    import jax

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


def _max_pool_reduce_window(x):
    """The 3×3 stride-1 max as XLA's reduce-window (the ``maxpool_reduce_window`` variant).

    What ``model.max_pool_3x3`` replaced: same values and gradient (first maximum per
    window), but its gradient on CPU is a select-and-scatter.
    """
    import flax.linen as nn

    return nn.max_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)))


def task_network(task: Mapping[str, Any]) -> Dict[str, Any]:
    """The network alone (fwd, fwd+bwd) under this process's XLA flags and a variant."""
    import jax
    import jax.numpy as jnp

    from pcal_jax import model as model_lib

    preset = _bench_presets()[task["preset"]]
    variant = task.get("variant", "baseline")
    if variant == "maxpool_reduce_window":
        model_lib.max_pool_3x3 = _max_pool_reduce_window  # looked up when the UNet is traced
    model = model_lib.make_model(preset.model)
    height, width = model.config.resolution
    variables = network_variables(model, depth_bias=BRANCH_BIAS["none"])
    nets = network_functions(model, variables, dtype="bfloat16" if variant == "bf16" else "float32")
    repeats = int(task.get("repeats", max(2, preset.repeats // 2)))
    images_all, _ = rendered_batch(1, height, width, seed=500)
    rows = []
    kinds = Counter()
    for nb in task.get("batches", preset.network_batches):
        images = jnp.asarray(np.repeat(images_all, nb, axis=0))
        row = {"batch": nb}
        for kind in ("fwd", "fwdbwd"):
            compiled, compile_s = _compile(nets[kind], variables["params"], images)
            result = _block(compiled(variables["params"], images))
            times = [_timed(compiled, variables["params"], images) for _ in range(repeats)]
            row[f"{kind}_s"], row[f"{kind}_compile_s"] = _median(times), compile_s
            if kind == "fwd":
                row["fwd_checksum"] = [float(jnp.mean(result)), float(jnp.mean(jnp.abs(result)))]
                if task.get("dump"):  # the parent compares every variant's output with the baseline's
                    np.save(f"{task['dump']}-{nb}.npy", np.asarray(result))
            text = compiled.as_text()
            kinds.update(re.findall(r'"kind":"(__\w+)"', text))
            kinds.update(re.findall(r'custom_call_target="(\w+)"', text))
            kinds["convolution (XLA)"] += len(re.findall(r" convolution\(", text))
        rows.append(row)
    return {"variant": variant, "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows, "emitted": dict(kinds)}


# --------------------------------------------------------------------------- PyTorch reference


def torch_unet(config):
    """A PyTorch ``nn.Module`` of the Pano3D-layout UNet of ``config`` (``pcal_jax.model``'s layout).

    Same modules and state-dict keys as Pano3D (``enc.enc_block{f}.enc{f}_{i}.conv.weight``,
    ``…activation.bn.*``, ``down.down{f}.filter``, ``bottleneck.bottleneck{i}``,
    ``up.up{f}.1.weight``, ``dec.dec_block{f}.dec{f}_{i}``, ``pred.conv``), so
    ``pcal_jax.convert.import_pano3d_state_dict(module.state_dict())`` gives the Flax
    variables of exactly this network — which is how its faithfulness is tested.
    """
    import collections

    import torch
    from torch import nn

    class ReluBN(nn.Module):
        def __init__(self, channels):
            super().__init__()
            self.bn = nn.BatchNorm2d(channels, eps=config.bn_epsilon, momentum=1.0 - config.bn_momentum)

        def forward(self, x):
            return self.bn(torch.relu(x))

    class ConvBlock(nn.Module):
        def __init__(self, cin, cout):
            super().__init__()
            self.conv = nn.Conv2d(cin, cout, 3, padding=1, bias=True)
            self.activation = ReluBN(cout)

        def forward(self, x):
            return self.activation(self.conv(x))

    def blocks(prefix, cin, cout, count):
        return nn.Sequential(collections.OrderedDict(
            (f"{prefix}{i}", ConvBlock(cin if i == 0 else cout, cout)) for i in range(count)))

    class AntialiasedMaxPool(nn.Module):
        def __init__(self, channels):
            super().__init__()
            blur = torch.tensor([1.0, 2.0, 1.0])
            blur = (blur[:, None] * blur[None, :]) / 16.0
            self.register_buffer("filter", blur[None, None].repeat(channels, 1, 1, 1))
            self.channels = channels

        def forward(self, x):
            x = nn.functional.max_pool2d(x, 3, stride=1, padding=1)
            x = nn.functional.pad(x, (1, 1, 1, 1), mode="reflect")
            return nn.functional.conv2d(x, self.filter, stride=2, groups=self.channels)

    class Pred(nn.Module):
        def __init__(self, cin):
            super().__init__()
            self.conv = nn.Conv2d(cin, 1, 1, bias=True)
            nn.init.constant_(self.conv.bias, config.depth_bias_init)

        def forward(self, x):
            return torch.relu(self.conv(x))

    class UNet(nn.Module):
        def __init__(self):
            super().__init__()
            feats, per = config.features, config.convs_per_block
            self.enc = nn.ModuleDict()
            self.down = nn.ModuleDict()
            cin = 3
            for f in feats:
                self.enc[f"enc_block{f}"] = blocks(f"enc{f}_", cin, f, per)
                self.down[f"down{f}"] = AntialiasedMaxPool(f)
                cin = f
            self.bottleneck = blocks("bottleneck", cin, config.bottleneck, config.bottleneck_blocks)
            self.up = nn.ModuleDict()
            self.dec = nn.ModuleDict()
            for f in reversed(feats):
                self.up[f"up{f}"] = nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                                                  nn.Conv2d(2 * f, f, 1, bias=False))
                self.dec[f"dec_block{f}"] = blocks(f"dec{f}_", 2 * f, f, per)
            self.pred = Pred(feats[0])

        def forward(self, x):  # x: (B, 3, H, W)
            skips = []
            for f in config.features:
                x = self.enc[f"enc_block{f}"](x)
                skips.append(x)
                x = self.down[f"down{f}"](x)
            x = self.bottleneck(x)
            for f, skip in zip(reversed(config.features), reversed(skips)):
                x = torch.cat([self.up[f"up{f}"](x), skip], dim=1)
                x = self.dec[f"dec_block{f}"](x)
            return self.pred(x)[:, 0]

    return UNet()


def task_torch(task: Mapping[str, Any]) -> Dict[str, Any]:
    """PyTorch UNet (same weights as the Flax one) fwd and fwd+bwd, NCHW and channels_last."""
    try:
        import torch
    except ImportError:
        return {"skipped": "torch is not installed (pip install torch==2.13.0 for the CPU build)"}
    import jax.numpy as jnp

    from pcal_jax.convert import import_pano3d_state_dict
    from pcal_jax.model import make_model

    preset = _bench_presets()[task["preset"]]
    model = make_model(preset.model)
    cfg = model.config
    height, width = cfg.resolution
    torch.manual_seed(0)
    net = torch_unet(cfg).eval()  # eval: BatchNorm with running statistics, as adaptation runs
    with torch.no_grad():  # non-trivial BN statistics, so the comparison exercises them
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.1, 0.1)
                module.running_var.uniform_(0.5, 1.5)
    # Timings first, before JAX or the renderer (Embree's worker threads) have run in this
    # process: their idle thread pools otherwise compete with OpenMP's (measured 10–50× slower).
    repeats = int(task.get("repeats", max(2, preset.repeats // 2)))
    rows = []
    gen = torch.Generator().manual_seed(1)
    for nb in task.get("batches", preset.torch_batches):
        x = torch.rand(nb, 3, height, width, generator=gen)
        for layout in ("nchw", "channels_last"):
            m = net.to(memory_format=torch.channels_last) if layout == "channels_last" else net.to(
                memory_format=torch.contiguous_format)
            xin = x.to(memory_format=torch.channels_last) if layout == "channels_last" else x

            def fwd():
                with torch.no_grad():
                    return m(xin)

            def fwdbwd():
                m.zero_grad(set_to_none=True)
                out = m(xin).sum()
                out.backward()
                return out

            row = {"batch": nb, "layout": layout}
            for name, fn in (("fwd", fwd), ("fwdbwd", fwdbwd)):
                fn()  # warm-up (oneDNN primitive creation)
                times = []
                for _ in range(repeats):
                    start = time.perf_counter()
                    fn()
                    times.append(time.perf_counter() - start)
                row[f"{name}_s"] = _median(times)
            rows.append(row)
    net = net.to(memory_format=torch.contiguous_format)
    variables, _, _ = import_pano3d_state_dict(net.state_dict(), config=cfg)
    images_np, _ = rendered_batch(1, height, width, seed=600)
    flax_out = np.asarray(model.apply(variables, jnp.asarray(images_np), train=False))
    with torch.no_grad():
        torch_out = net(torch.from_numpy(images_np).permute(0, 3, 1, 2).contiguous()).numpy()
    return {"torch_version": torch.__version__, "threads": torch.get_num_threads(), "rows": rows,
            "max_abs_diff_vs_flax": float(np.max(np.abs(flax_out - torch_out))),
            "output_scale": float(np.max(np.abs(flax_out)))}


def _interleaved_ab(programs: Mapping[str, Any], args: Sequence[Any], repeats: int) -> Dict[str, Any]:
    """Median seconds of each compiled program on ``args``, timed alternately, and how far the
    others' outputs are from the first's: {"<name>_s": ..., "rel_diff": max |Δ| / max |output|}."""
    import jax
    import jax.numpy as jnp

    outs = [jax.tree_util.tree_leaves(_block(fn(*args))) for fn in programs.values()]
    scale = max(float(jnp.max(jnp.abs(a))) for a in outs[0])
    diff = max(float(jnp.max(jnp.abs(a - b))) for other in outs[1:] for a, b in zip(outs[0], other))
    times: Dict[str, List[float]] = {name: [] for name in programs}
    for _ in range(repeats):  # alternately: load drifts hit every program alike
        for name, fn in programs.items():
            times[name].append(_timed(fn, *args))
    row = {f"{name}_s": _median(ts) for name, ts in times.items()}
    row["rel_diff"] = diff / scale if scale > 0 else diff
    return row


def task_maxpool(task: Mapping[str, Any]) -> Dict[str, Any]:
    """The network's fwd+bwd with ``model.max_pool_3x3`` vs XLA's reduce-window max, interleaved.

    Both programs are compiled in this one process (the pool is looked up when the UNet is
    traced) and timed alternately, so load drifts hit both alike; the gradients must agree.
    """
    import jax.numpy as jnp

    from pcal_jax import model as model_lib

    preset = _bench_presets()[task["preset"]]
    model = model_lib.make_model(preset.model)
    height, width = model.config.resolution
    variables = network_variables(model, depth_bias=BRANCH_BIAS["none"])
    repeats = int(task.get("repeats", preset.repeats))
    images_all, _ = rendered_batch(1, height, width, seed=500)
    slices = model_lib.max_pool_3x3
    rows = []
    for nb in task.get("batches", preset.network_batches):
        images = jnp.asarray(np.repeat(images_all, nb, axis=0))
        compiled = {}
        for name, pool in (("reduce_window", _max_pool_reduce_window), ("slices", slices)):
            model_lib.max_pool_3x3 = pool
            try:
                nets = network_functions(model, variables)
                compiled[name], _ = _compile(nets["fwdbwd"], variables["params"], images)
            finally:
                model_lib.max_pool_3x3 = slices
        row = _interleaved_ab(compiled, (variables["params"], images), repeats)
        rows.append({"batch": nb, "grad_rel_diff": row.pop("rel_diff"), **row})
    return {"rows": rows, "repeats": repeats}


def task_ynn(task: Mapping[str, Any]) -> Dict[str, Any]:
    """The network under XLA's default options vs the project's step options, interleaved.

    At the batches a step of ``ours`` runs the network at (B images, B·N_aug views): forward and
    fwd+bwd, each compiled from one lowering twice (``compiler_options`` {} and
    ``adapt.step_compiler_options()``: on CPU, YNNPACK fusions off) and timed alternately.
    """
    import jax.numpy as jnp

    from pcal_jax import adapt
    from pcal_jax import model as model_lib

    preset = _bench_presets()[task["preset"]]
    model = model_lib.make_model(preset.model)
    height, width = model.config.resolution
    variables = network_variables(model, depth_bias=BRANCH_BIAS["none"])
    repeats = int(task.get("repeats", preset.repeats))
    cfg = preset.adapt
    batches = task.get("batches", sorted({cfg.batch_size, cfg.batch_size * cfg.num_views}))
    options = adapt.step_compiler_options()
    images_all, _ = rendered_batch(1, height, width, seed=500)
    nets = network_functions(model, variables)
    rows = []
    for nb in batches:
        images = jnp.asarray(np.repeat(images_all, nb, axis=0))
        for kind in ("fwd", "fwdbwd"):
            lowered = nets[kind].lower(variables["params"], images)
            compiled = {"xla_default": lowered.compile(), "project": _compile_lowered(lowered, options)}
            counts = {name: c.as_text().count("__ynn_fusion") for name, c in compiled.items()}
            row = _interleaved_ab(compiled, (variables["params"], images), repeats)
            rows.append({"batch": nb, "kind": kind, "ynn_fusions": counts, **row})
    return {"rows": rows, "repeats": repeats, "options": options}


def task_remat(task: Mapping[str, Any]) -> Dict[str, Any]:
    """XLA temporaries and time of two network passes' gradient (ours' shape) under remat policies.

    The loss sums the product of two predictions, the second on images scaled by a stop-gradient
    of the first (as ours' views depend on D̂), so both passes' activations meet at the loss. Each
    pass is wrapped in ``jax.checkpoint`` with the policy (``none``: no checkpoint); compiled with
    the preset's step options, timed alternately.
    """
    import jax
    import jax.numpy as jnp

    from pcal_jax import model as model_lib

    preset = _bench_presets()[task["preset"]]
    model = model_lib.make_model(preset.model)
    height, width = model.config.resolution
    variables = network_variables(model, depth_bias=BRANCH_BIAS["none"])
    stats = variables["batch_stats"]
    repeats = int(task.get("repeats", preset.repeats))
    nb = int(task.get("batch", preset.adapt.batch_size))
    options = _step_options(preset.step_compiler_options)
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(2, nb, height, width, 3)).astype(np.float32))

    def apply(params, x):
        return model.apply({"params": params, "batch_stats": stats}, x, train=False)

    policies = {"none": None, "dots_saveable": jax.checkpoint_policies.dots_saveable,
                "nothing_saveable": jax.checkpoint_policies.nothing_saveable}
    compiled, temp = {}, {}
    for name, policy in policies.items():
        fn = apply if policy is None else jax.checkpoint(apply, policy=policy)

        def loss(params, fn=fn):
            first = fn(params, images[0])
            second = fn(params, images[1] * jax.lax.stop_gradient(jnp.mean(first)))
            return jnp.sum(first * second)

        compiled[name], _ = _compile(jax.jit(jax.grad(loss)), variables["params"], options=options)
        temp[name] = _xla_memory(compiled[name]).get("temp_mb")
    row = _interleaved_ab(compiled, (variables["params"],), repeats)
    return {"batch": nb, "repeats": repeats, "options": options, "temp_mb": temp,
            "time_s": {name: row[f"{name}_s"] for name in policies}, "rel_diff": row["rel_diff"]}


TASKS = {"step": task_step, "knn": task_knn, "subsample": task_subsample, "adapt": task_adapt,
         "devices": task_devices, "network": task_network, "torch": task_torch, "maxpool": task_maxpool,
         "ynn": task_ynn, "remat": task_remat}


def _child_main(spec: str) -> int:
    task = json.loads(spec)
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    result = TASKS[task["kind"]](task)
    result.update({"wall_s": time.perf_counter() - start, "load_before": load_before,
                   "load_after": os.getloadavg()[0], "peak_rss_mb": peak_rss_mb()})
    print(_RESULT_TAG + json.dumps(result, default=_json_default), flush=True)
    return 0


def _json_default(obj):
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


# ---------------------------------------------------------------------------------------
# Parent: run children, render tables.
# ---------------------------------------------------------------------------------------


def run_child(task: Mapping[str, Any], *, env: Optional[Mapping[str, str]] = None, timeout: float = 1200,
              echo: bool = True) -> Dict[str, Any]:
    """Run one task in a fresh interpreter; its result dict, or ``{"error": ...}``."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    full_env.setdefault("PYTHONPATH", str(REPO))
    cmd = [sys.executable, "-m", "experiments.bench", "--child", json.dumps(task)]
    label = " ".join(f"{k}={v}" for k, v in task.items() if k not in ("preset",))
    if echo:
        print(f"  [{time.strftime('%H:%M:%S')}] {label} {('XLA_FLAGS=' + env['XLA_FLAGS']) if env and env.get('XLA_FLAGS') else ''}",
              flush=True)
    try:
        proc = subprocess.run(cmd, cwd=REPO, env=full_env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s", "task": dict(task)}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(_RESULT_TAG):
            return json.loads(line[len(_RESULT_TAG):])
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-12:]
    return {"error": f"child exited with {proc.returncode}: " + " | ".join(tail), "task": dict(task)}


def _fmt_s(x: Optional[float]) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    if x >= 10:
        return f"{x:.1f} s"
    if x >= 1:
        return f"{x:.2f} s"
    return f"{x * 1e3:.0f} ms" if x >= 0.01 else f"{x * 1e3:.1f} ms"


def _fmt_mb(x: Optional[float]) -> str:
    if x is None:
        return "—"
    return f"{x / 1024:.2f} GB" if x >= 1024 else f"{x:.0f} MB"


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _load_note(results: Sequence[Mapping[str, Any]]) -> str:
    loads = [r[k] for r in results for k in ("load_before", "load_after") if k in r]
    return f"load average (1 min) {min(loads):.1f}–{max(loads):.1f}" if loads else "load average —"


def _errors(results: Sequence[Mapping[str, Any]]) -> str:
    errs = [r for r in results if "error" in r]
    return "".join(f"\n\n**failed**: `{json.dumps(r.get('task'))}`: {r['error']}" for r in errs)


WORK_LABEL = {"fwdbwd": "fwd+bwd", "fwd": "fwd", "ref": "ref fwd", "fwd_train": "train fwd"}


def _work_text(work: Sequence[str]) -> str:
    counts = Counter(work)
    parts = []
    for item, c in counts.items():
        kind, nb = item.split("@")
        parts.append(("2×" if c == 2 else "") + f"{WORK_LABEL[kind]}({nb})")
    return " + ".join(parts) if parts else "none"


def _networks_note(results: Sequence[Mapping[str, Any]]) -> str:
    """' Network: …' naming the weights the steps ran with (``step_network``), '' if unrecorded."""
    names = sorted({text for r in results for text in r.get("networks", {}).values()})
    return f" Network: {'; '.join(names)} (`bench.step_network`)." if names else ""


def render_step(results: Sequence[Mapping[str, Any]], preset: BenchPreset) -> str:
    ok = [r for r in results if "error" not in r]
    rows = []
    for r in ok:
        for br, median in r["step_median_s"].items():
            req = r.get("required_s", {}).get(br) or 0.0
            stretch = r["logs"].get(br, {}).get("stretch_views")
            name = r["method"] + (f" (stretch {'taken' if stretch and stretch > 0 else 'not taken'})"
                                  if r["method"] in ("ours", "tent") else "")
            rows.append([
                name, _fmt_s(median), _fmt_s(median / max(r["samples"], 1)), f"{r['compile_s']:.1f} s",
                _fmt_mb((r.get("step_running_peak_rss_mb") or {}).get(br)),
                _fmt_mb(r.get("step_peak_rss_mb", r["peak_rss_mb"])), _fmt_mb(r["xla_memory"].get("temp_mb")),
                _work_text(r.get("required_work", {}).get(br, [])), _fmt_s(req) if req else "—",
                f"{median / req:.2f}" if req else "—",
            ])
    header = ["method", "adapt_step / call", "/ augmented sample", "compile", "peak RSS, stepping",
              "peak RSS, with compile", "XLA temp", "required network work", "required time",
              "overhead (step / required)"]
    cfg = preset.adapt
    text = (f"Batch B = {cfg.batch_size}, N_aug = {cfg.num_views}, M = {cfg.num_points} points per cloud, "
            f"kNN chunk {cfg.knn_chunk}; medians of {preset.repeats} calls after the first; network and step "
            f"timed interleaved in the same process. Samples per step: B·(1 + N_aug) for ours/tent/photometric, "
            f"B otherwise. Peak RSS of the child process, before anything else runs in it: *stepping*, the "
            f"high-water mark of the branch's first call of the compiled step, reset just before it, with the "
            f"heap the compiler freed given back to the OS first (JAX runtime, program, inputs, XLA's buffers "
            f"and the states made so far — one for the first row of a method, both for the second: what a "
            f"sweep holds while it adapts; `bench.reset_peak_rss`, `bench.release_freed_heap`); *with "
            f"compile*, the process's peak including the compiler's (paid once per program, and not at all "
            f"when the persistent compilation cache has it); "
            f"XLA temp: the step's temporary buffers as XLA's buffer assignment sizes them."
            + _networks_note(ok)
            + _options_note(ok) + "\n\n" + _table(header, rows))
    nets = [r for r in ok if r.get("network_s")]
    if nets:
        seen: Dict[str, float] = {}
        for r in nets:
            for k, v in r["network_s"].items():
                seen.setdefault(k, v)
        net_rows = [[WORK_LABEL[k.split("@")[0]], k.split("@")[1], _fmt_s(v),
                     _fmt_s(v / int(k.split("@")[1]))] for k, v in sorted(seen.items(), key=lambda kv: (kv[0].split("@")[0], int(kv[0].split("@")[1])))]
        text += "\n\nThe network alone (first child that needed each shape):\n\n" + _table(
            ["evaluation", "batch", "time", "per image"], net_rows)
    prof = [r for r in ok if r.get("profile_ms")]
    for r in prof:
        total = sum(r["profile_ms"].values())
        prow = [[k, f"{v:.0f} ms", f"{100 * v / total:.0f} %"] for k, v in sorted(r["profile_ms"].items(), key=lambda kv: -kv[1])]
        text += (f"\n\nWhere the time of `{r['method']}`'s step goes (XLA profile, exclusive time of each "
                 f"thunk attributed to the source file/function that emitted it; sums thread time, so it can "
                 f"exceed the wall time when thunks run concurrently):\n\n" + _table(["part", "time / call", "share"], prow))
    return text + _errors(results)


def _options_note(results: Sequence[Mapping[str, Any]]) -> str:
    """' Steps compiled with XLA options ...' when any step was (``compiler_options``)."""
    used = sorted({json.dumps(r.get("compiler_options") or {}, sort_keys=True) for r in results} - {"{}"})
    if not used:
        return ""
    text = "; ".join(", ".join(f"`{k}={v}`" for k, v in json.loads(u).items()) for u in used)
    return (f" Steps, and the network-alone programs they are compared with, compiled with the XLA options "
            f"{text} (`adapt.make_adapt_step(compiler_options=...)`; `adapt.step_compiler_options()` when none is given).")


def render_knn(results, preset) -> str:
    ok = [r for r in results if "error" not in r]
    text = ""
    for r in ok:
        c = r["clouds"]
        per = lambda row, key: _fmt_s(row[key] / c) if key in row else "—"  # noqa: E731
        def ratio(row, fast):
            return f"{row['dense_brute_s'] / row[fast]:.1f}×" if "dense_brute_s" in row and fast in row else "—"

        rows = [[row["M"], per(row, "knn_s"), per(row, "dense_brute_s"), per(row, "dense_grid_xla_s"),
                 ratio(row, "dense_grid_xla_s"), per(row, "dense_grid_s"), ratio(row, "dense_grid_s"),
                 per(row, "chamfer_normal_fwdbwd_s")] for row in r["rows"]]
        h, w = r["resolution"]
        text += (f"Times per cloud ({c} clouds per call, vmapped as in a step), k = {r['k']}, query chunk "
                 f"{r['chunk']}. `M × M`: brute-force top-{r['k']} of M random queries among M random points. "
                 f"`M × {h}·{w}`: M queries among every pixel of a rendered {h}×{w} panorama's forward-splatted "
                 f"view (the losses' dense references): brute force, and the tile-pruned grid search (same "
                 f"neighbours; each query opens the tiles of smallest bound until none left can hold a nearer "
                 f"point) written in XLA ops (`pointcloud._select_neighbours_grid_xla`: 4 tiles at once, the few "
                 f"queries not then provably done finish in compact batches) and as the native custom call "
                 f"(`pcal_jax.native`, what `pointcloud.knn` runs on CPU when it is built; — where it is not). "
                 f"Speed-ups against brute force. `Chamfer + normal`: `losses.chamfer_normal_loss` with M "
                 f"queries, value and gradient w.r.t. both depth maps (two dense searches, PCA normals).\n\n" + _table(
                     ["M", "kNN M × M", f"kNN M × {h * w} brute", f"grid, XLA ops", "speed-up",
                      "grid, native", "speed-up", "Chamfer + normal fwd+bwd"], rows))
    return text + _errors(results)


def render_scaling(results, preset) -> str:
    ok = [r for r in results if "error" not in r]
    text = ""
    for axis, label in (("B", "batch size B"), ("N", "N_aug")):
        sel = [r for r in ok if r.get("axis") == axis]
        if axis == "N":  # the preset's own (B, N_aug) point, measured on the batch line
            sel += [r for r in ok if r.get("axis") == "B" and r["B"] == preset.adapt.batch_size
                    and r["N"] == preset.adapt.num_views]
        if not sel:
            continue
        sel.sort(key=lambda r: r[axis])
        xs = np.asarray([r["B"] * (1 + r["N"]) for r in sel], np.float64)
        ys = np.asarray([r["step_median_s"]["none"] for r in sel], np.float64)
        fit = ""
        if len(sel) >= 2:
            slope, intercept = np.polyfit(xs, ys, 1)
            pred = slope * xs + intercept
            resid = float(np.max(np.abs(pred - ys) / ys))
            fit = (f"\n\nLinear fit in samples S = B·(1 + N_aug): t ≈ {intercept:.2f} s + {slope * 1e3:.1f} ms · S "
                   f"(largest relative residual {100 * resid:.0f} %).")
        rows = [[r["B"], r["N"], r["B"] * (1 + r["N"]), _fmt_s(r["step_median_s"]["none"]),
                 _fmt_s(r["step_median_s"]["none"] / (r["B"] * (1 + r["N"]))), f"{r['compile_s']:.1f} s",
                 _fmt_mb(r["peak_rss_mb"])] for r in sel]
        text += (f"\n\n`ours` vs {label}:\n\n" + _table(
            ["B", "N_aug", "samples", "step", "per sample", "compile", "peak RSS"], rows) + fit)
    return text.strip() + _errors(results)


def render_devices(results, preset) -> str:
    ok = [r for r in results if "error" not in r]
    rows = [[r["method"], r["devices"], r["platform"], _fmt_s(r["single_s"]), _fmt_s(r["sharded_s"]),
             f"{r['single_s'] / r['sharded_s']:.2f}×", f"{r['loss_rel_diff']:.1e}", f"{r['grad_rel_diff']:.1e}",
             f"{r['param_diff_lr']:.1e}"]
            for r in ok]
    b = ok[0]["B"] if ok else preset.adapt.batch_size
    text = (f"B = {b}: the same jitted step on one device and with the batch axis sharded over D "
            f"devices (`NamedSharding(mesh, P('data'))`, state replicated); XLA's SPMD partitioner inserts "
            f"the gradient all-reduce. On CPU the devices are `--xla_force_host_platform_device_count=D` "
            f"virtual devices sharing this machine's cores. Differences sharded vs one device: of the loss "
            f"(relative), of the gradient (Adam's first moment, relative to its largest entry), of the new "
            f"parameters in units of the learning rate (Adam's first step normalises every gradient entry, "
            f"so entries that are float noise near ε move by a noisy fraction of lr). `gt_training` is the "
            f"control: a loss without discrete choices; ours' kNN selections and splat rounding turn "
            f"last-bit differences of the per-device convolutions into small gradient differences.\n\n"
            + _table(["method", "devices", "platform", "1 device", "sharded", "speed-up", "loss rel Δ", "gradient rel Δ",
                      "params Δ / lr"], rows))
    return text + _errors(results)


def render_subsample(results, preset) -> str:
    ok = [r for r in results if "error" not in r]
    text = ""
    for r in ok:
        rows = []
        for row in r["rows"]:
            label = f"{row['M']} (every pixel once)" if row["M"] == r["full_points"] else row["M"]
            rows.append([label, f"{row['chamfer_mean']:.5f} ± {row['chamfer_std']:.5f}",
                         f"{100 * (row['chamfer_mean'] / r['chamfer_full'] - 1):+.1f} %",
                         f"{row['normal_mean']:.5f} ± {row['normal_std']:.5f}",
                         f"{100 * (row['normal_mean'] / r['normal_full'] - 1):+.1f} %",
                         f"{row['grad_cosine']:.3f}", f"{row['mean_grad_cosine']:.3f}"])
        rows.append(["full, solid-angle weighted (reference)", f"{r['chamfer_full']:.5f}", "0",
                     f"{r['normal_full']:.5f}", "0", "1", "1"])
        text += (f"Chamfer (m²) and normal (m) losses with M query points per view (references: every pixel) "
                 f"against their full-resolution value, mean ± std over {r['seeds']} subsampling keys, "
                 f"{r['views']} pose views of the network's own predictions; network: {r['network']}; images: "
                 f"{r['data']}. The M-point losses draw queries ∝ cos(latitude), so the full-resolution value "
                 f"they estimate is the solid-angle-weighted mean over every pixel "
                 f"(`experiments.bench.weighted_full_chamfer_normal`); `num_points = H·W` instead averages "
                 f"every pixel once (poles over-weighted). `grad cos`: cosine between the gradient w.r.t. the "
                 f"network's parameters and the reference's — of one key, and of the mean over the keys.\n\n"
                 + _table(["M", "Chamfer", "vs full", "normal", "vs full", "grad cos (1 key)",
                           "grad cos (mean of keys)"], rows))
    return text + _errors(results)


def render_adapt(results, preset) -> str:
    ok = sorted([r for r in results if "error" not in r], key=lambda r: r["M"])
    rows = [[r["M"], f"{r['mae_before']:.4f}", f"{r['mae']:.4f}", f"{100 * (r['mae'] / r['mae_before'] - 1):+.1f} %",
             r["steps"], r["skipped"], _fmt_s(r["wall_s"])] for r in ok]
    note = (f"`ours`, online protocol (reset per scene, one epoch, evaluate after), {ok[0]['images']} images; "
            f"network: {ok[0]['network']}; {ok[0]['data']}.\n\n") if ok else ""
    return note + _table(["M", "MAE before", "MAE adapted", "change", "steps", "skipped", "wall"], rows) + _errors(results)


def _best_rounds(results: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """One result per (variant, flags): per batch, the fastest round's fwd and fwd+bwd."""
    merged: Dict[Tuple[str, str], Dict[str, Any]] = {}
    for r in results:
        key = (r["variant"], r["xla_flags"])
        if key not in merged:
            merged[key] = {**r, "rows": [dict(row) for row in r["rows"]], "rounds": 1}
            continue
        m = merged[key]
        m["rounds"] += 1
        m["max_abs_diff"] = max(m.get("max_abs_diff", 0.0), r.get("max_abs_diff", 0.0))
        for mine, other in zip(m["rows"], r["rows"]):
            for field in ("fwd_s", "fwdbwd_s"):
                mine[field] = min(mine[field], other[field])
    return list(merged.values())


def render_xla(results, preset) -> str:
    ok = _best_rounds([r for r in results if "error" not in r])
    base = {row["batch"]: row for r in ok if r["variant"] == "baseline" and not r["xla_flags"] for row in r["rows"]}
    rows = []
    for r in ok:
        for row in r["rows"]:
            ref = base.get(row["batch"])
            speed = f"{ref['fwdbwd_s'] / row['fwdbwd_s']:.2f}×" if ref else "—"
            emitted = ", ".join(f"{k} ×{v}" for k, v in sorted(r["emitted"].items()))
            rows.append([r["variant"], f"`{r['xla_flags']}`" if r["xla_flags"] else "(none)", row["batch"],
                         _fmt_s(row["fwd_s"]), _fmt_s(row["fwdbwd_s"]), speed,
                         r.get("max_abs_diff", "—") if isinstance(r.get("max_abs_diff"), str) else
                         (f"{r['max_abs_diff']:.1e}" if r.get("max_abs_diff") is not None else "—"), emitted])
    rounds = max((r["rounds"] for r in ok), default=0)
    text = (f"The UNet alone (eval-mode BatchNorm, gradient w.r.t. the parameters) under XLA CPU flags and "
            f"variants, one process per variant, {rounds} rotations through all variants, the faster one kept; "
            "speed-up of fwd+bwd against the baseline row, output difference of the forward against "
            "the baseline (same input). `emitted`: what the compiled program contains (library fusions, custom "
            "calls, plain XLA convolutions) — a flag that changes nothing there changes nothing.\n\n"
            + _table(["variant", "XLA_FLAGS", "batch", "fwd", "fwd+bwd", "speed-up", "max |Δ out|", "emitted"], rows))
    return text + _errors(results)


def render_torch(results, preset, xla: Optional[Sequence[Mapping[str, Any]]] = None) -> str:
    ok = [r for r in results if "error" not in r]
    if ok and "skipped" in ok[0]:
        return f"Skipped: {ok[0]['skipped']}."
    text = ""
    for r in ok:
        rows = [[row["batch"], row["layout"], _fmt_s(row["fwd_s"]), _fmt_s(row["fwdbwd_s"])] for row in r["rows"]]
        text += (f"PyTorch {r['torch_version']} ({r['threads']} threads), the same UNet "
                 f"(`experiments.bench.torch_unet`, weights shared through `pcal_jax.convert`: max |Δ| of the "
                 f"outputs vs Flax {r['max_abs_diff_vs_flax']:.1e} on outputs up to {r['output_scale']:.2f} m), "
                 f"eval-mode BatchNorm, gradient of the summed output.\n\n"
                 + _table(["batch", "layout", "fwd", "fwd+bwd"], rows))
    return text + _errors(results)


# ---------------------------------------------------------------------------------------
# BENCHMARKS.md blocks.
# ---------------------------------------------------------------------------------------


def update_benchmarks_text(text: str, blocks: Mapping[str, str], *, order: Sequence[str] = ()) -> str:
    """``text`` with the generated region's blocks ``blocks`` replaced or added.

    The generated region lies between ``BEGIN`` and ``END`` (appended at the end when
    absent); inside it, each block is ``<!-- bench:block KEY -->`` … ``<!-- bench:endblock -->``.
    Blocks not in ``blocks`` are kept as they are; everything outside the region is kept
    byte for byte. Blocks are written in ``order`` (keys not in it after, sorted).
    """
    for key in blocks:
        if not re.fullmatch(r"\S+", key):
            raise ValueError(f"block key must not contain whitespace: {key!r}")
    if BEGIN in text and END in text and text.index(BEGIN) < text.index(END):
        head, rest = text.split(BEGIN, 1)
        region, tail = rest.split(END, 1)
    else:
        head, region, tail = text.rstrip("\n") + "\n\n", "", "\n"
    existing = {m.group(1): m.group(2) for m in _BLOCK_RE.finditer(region)}
    existing.update({k: v.rstrip("\n") + "\n" for k, v in blocks.items()})
    rank = {k: i for i, k in enumerate(order)}
    keys = sorted(existing, key=lambda k: (rank.get(k, len(rank)), k))
    body = "".join(f"<!-- bench:block {k} -->\n{existing[k]}<!-- bench:endblock -->\n" for k in keys)
    return head + BEGIN + "\n" + body + END + tail


def block_order() -> List[str]:
    return [f"{p}:{s}" for p in ("default", "paper", "smoke") for s in SECTIONS]


def machine_line() -> str:
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            cpu = f"{names[0]} × {len(names)} logical CPUs"
    except OSError:
        pass
    dev = jax.devices()[0]
    return f"{cpu}; jax {jax.__version__}; default device {dev.platform}:{dev.device_kind}"


def _render_each(results, one: Callable[[Mapping[str, Any]], str]) -> str:
    """``one(result)`` for every result that ran, then the errors of those that did not."""
    return "".join(one(r) for r in results if "error" not in r) + _errors(results)


def _options_text(options: Mapping[str, Any], empty: str) -> str:
    return ", ".join(f"`{k}={v}`" for k, v in options.items()) or empty


def render_maxpool(results, preset) -> str:
    def one(r):
        rows = [[row["batch"], _fmt_s(row["reduce_window_s"]), _fmt_s(row["slices_s"]),
                 f"{row['reduce_window_s'] / row['slices_s']:.2f}×", f"{row['grad_rel_diff']:.1e}"] for row in r["rows"]]
        return (f"The UNet's fwd+bwd (gradient w.r.t. the parameters, eval-mode BatchNorm) with the 3×3 stride-1 "
                f"max of its anti-aliased pools as XLA's reduce-window (`flax.linen.max_pool`, whose gradient "
                f"is a select-and-scatter) and as `model.max_pool_3x3` (maxima of shifted slices, the gradient to "
                f"each window's first maximum); both compiled in one process and timed alternately, medians of "
                f"{r['repeats']} calls each. Gradient difference: max |Δ| over the parameters / max |gradient|.\n\n"
                + _table(["batch", "reduce-window", "shifted slices", "speed-up", "gradient difference"], rows))
    return _render_each(results, one)


def render_ynn(results, preset) -> str:
    def one(r):
        rows = [[row["kind"], row["batch"], _fmt_s(row["xla_default_s"]), _fmt_s(row["project_s"]),
                 f"{row['xla_default_s'] / row['project_s']:.2f}×", f"{row['rel_diff']:.1e}",
                 f"{row['ynn_fusions']['xla_default']} / {row['ynn_fusions']['project']}"] for row in r["rows"]]
        return (f"The UNet (eval-mode BatchNorm; fwd+bwd: gradient w.r.t. the parameters) at the batch sizes a "
                f"step of `ours` runs it at, one lowering compiled twice: with XLA's default options and with "
                f"the project's step options {_options_text(r['options'], '(none: not on CPU)')} "
                f"(`adapt.step_compiler_options()`, what `make_adapt_step` and pretraining use); timed "
                f"alternately, medians of {r['repeats']} calls each. Difference: max |Δ| of the outputs / max |output|.\n\n"
                + _table(["evaluation", "batch", "XLA defaults", "project options", "speed-up", "difference",
                          "YNN fusions (default / project)"], rows))
    return _render_each(results, one)


def render_remat(results, preset) -> str:
    def one(r):
        base_t, base_m = r["time_s"]["none"], r["temp_mb"]["none"]
        rows = [[name, _fmt_mb(r["temp_mb"][name]), _fmt_s(r["time_s"][name]),
                 f"{r['time_s'][name] / base_t:.2f}×", f"{r['temp_mb'][name] / base_m:.2f}×"]
                for name in r["time_s"]]
        return (f"Gradient w.r.t. the parameters of `sum(f(x₁) · f(x₂ · stop_gradient(mean f(x₁))))` — two "
                f"passes of the UNet at batch {r['batch']} whose activations meet at the loss, as the step of "
                f"`ours` has them — with each pass under `jax.checkpoint(policy=...)`; compiled with "
                f"{_options_text(r['options'], 'XLA defaults')}; medians of {r['repeats']} calls, timed "
                f"alternately; largest gradient difference {r['rel_diff']:.1e} relative.\n\n"
                + _table(["policy", "XLA temp", "time", "time vs none", "temp vs none"], rows))
    return _render_each(results, one)


# ---------------------------------------------------------------------------------------
# Plans: which children a section runs.
# ---------------------------------------------------------------------------------------

XLA_ROUNDS = 2
XLA_VARIANTS = (
    ("baseline", ""),
    ("baseline", "--xla_cpu_experimental_ynn_fusion_type="),
    ("baseline", "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"),
    ("baseline", "--xla_cpu_enable_fast_math=true"),
    # Fast math that keeps the IEEE semantics the step relies on (inf distances of invalid
    # references, NaN detection of the non-finite-update skip).
    ("baseline", "--xla_cpu_enable_fast_math=true --xla_cpu_fast_math_honor_nans=true "
                 "--xla_cpu_fast_math_honor_infs=true --xla_cpu_fast_math_honor_division=true "
                 "--xla_cpu_fast_math_honor_functions=true"),
    ("baseline", "--xla_cpu_prefer_vector_width=512"),
    ("bf16", ""),
    ("maxpool_reduce_window", ""),
)


def section_tasks(section: str, preset: BenchPreset, methods: Sequence[str], repeats: Optional[int]
                  ) -> List[Tuple[Dict[str, Any], Dict[str, str]]]:
    """[(task, extra env), ...] of one section."""
    base = {"preset": preset.name}
    if repeats:
        base["repeats"] = repeats
    if section == "step":
        out = []
        for m in methods:
            task = {**base, "kind": "step", "method": m}
            if m in ("ours", "tent"):
                task["branches"] = ["none", "stretch"]
            if m == "ours":
                task["profile"] = True
            out.append((task, {}))
        return out
    if section == "knn":
        return [({**base, "kind": "knn"}, {})]
    if section == "scaling":
        cfg = preset.adapt
        out = []
        for b in preset.scaling_batches:
            out.append(({**base, "kind": "step", "method": "ours", "network": False, "axis": "B",
                         "overrides": {"batch_size": b}}, {}))
        for n in preset.scaling_views:
            if n == cfg.num_views and cfg.batch_size in preset.scaling_batches:
                continue  # the (B, N_aug) point already on the batch line
            out.append(({**base, "kind": "step", "method": "ours", "network": False, "axis": "N",
                         "overrides": {"num_views": n}}, {}))
        return out
    if section == "devices":
        # The batch must split evenly over every device count measured.
        b = math.lcm(*preset.devices)
        b = b * -(-preset.adapt.batch_size // b)
        # gt_training is the control: a loss without discrete selections (kNN, splat rounding).
        return [({**base, "kind": "devices", "devices": d, "method": m, "overrides": {"batch_size": b}},
                 {"XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={d}").strip()})
                for m in ("ours", "gt_training") for d in preset.devices]
    if section == "subsample":
        return [({**base, "kind": "subsample"}, {})]
    if section == "adapt":
        return [({**base, "kind": "adapt", "M": m}, {}) for m in preset.subsample_points]
    if section == "xla":
        # Flags need a process each, so variants cannot be interleaved within one: rotate
        # through them XLA_ROUNDS times instead and keep each one's best round.
        return [({**base, "kind": "network", "variant": v, "round": r}, {"XLA_FLAGS": flags})
                for r in range(XLA_ROUNDS) for v, flags in XLA_VARIANTS]
    if section == "torch":
        return [({**base, "kind": "torch"}, {})]
    if section == "maxpool":
        return [({**base, "kind": "maxpool"}, {})]
    if section == "ynn":
        return [({**base, "kind": "ynn"}, {})]
    if section == "remat":
        return [({**base, "kind": "remat"}, {})]
    raise KeyError(section)


RENDER = {"step": render_step, "knn": render_knn, "scaling": render_scaling, "devices": render_devices,
          "subsample": render_subsample, "adapt": render_adapt, "xla": render_xla, "torch": render_torch,
          "maxpool": render_maxpool, "ynn": render_ynn, "remat": render_remat}

TITLES = {"step": "adapt_step per method, the network alone, overhead", "knn": "KD-free kNN / Chamfer vs points per cloud",
          "scaling": "scaling with batch size and N_aug", "devices": "data-parallel scaling (jax.sharding)",
          "subsample": "subsampled Chamfer/normal vs full resolution", "adapt": "adapted MAE vs M",
          "xla": "XLA CPU flags and variants (the network alone)", "torch": "PyTorch reference UNet (oneDNN)",
          "maxpool": "max-pool as shifted slices vs reduce-window (the network alone)",
          "ynn": "YNNPACK fusions on/off: XLA's default options vs the project's step options (the network alone)",
          "remat": "rematerialisation of the network's two passes: XLA temporaries and time"}


def run_section(section: str, preset: BenchPreset, methods: Sequence[str], *, repeats: Optional[int] = None,
                timeout: Optional[float] = None, dump_dir: Optional[str] = None,
                xla_flags: str = "") -> List[Dict[str, Any]]:
    results = []
    for index, (task, env) in enumerate(section_tasks(section, preset, methods, repeats)):
        if xla_flags:
            env = dict(env)
            env["XLA_FLAGS"] = " ".join(f for f in (env.get("XLA_FLAGS", os.environ.get("XLA_FLAGS", "")), xla_flags) if f)
        if section == "xla" and dump_dir:
            task = {**task, "dump": str(Path(dump_dir) / f"variant{index}")}
        result = run_child(task, env=env or None, timeout=timeout or preset.timeout_s)
        if "axis" in task and "error" not in result:
            result["axis"] = task["axis"]
        results.append(result)
    if section == "xla" and dump_dir:
        _xla_diffs(results, Path(dump_dir), preset)
    return results


def _xla_diffs(results: List[Dict[str, Any]], dump_dir: Path, preset: BenchPreset) -> None:
    """Forward-output difference of each variant against the first (baseline, no flags) one."""
    for nb in preset.network_batches:
        ref_path = dump_dir / f"variant0-{nb}.npy"
        if not ref_path.exists():
            continue
        ref = np.load(ref_path)
        for index, r in enumerate(results):
            path = dump_dir / f"variant{index}-{nb}.npy"
            if "error" not in r and path.exists():
                diff = float(np.max(np.abs(np.load(path) - ref)))
                r["max_abs_diff"] = max(r.get("max_abs_diff", 0.0), diff)


def render_block(section: str, preset: BenchPreset, results: Sequence[Mapping[str, Any]], command: str) -> str:
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    body = RENDER[section](results, preset)
    return (f"### {preset.name} preset: {TITLES[section]}\n\n"
            f"`{command}` — {stamp}; {machine_line()}; {_load_note(results)}.\n\n{body}\n")


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--child"]:
        return _child_main(argv[1])
    parser = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="default", help="default | paper | smoke (default: default)")
    parser.add_argument("--methods", help="comma-separated method ids for the step section (default: the preset's)")
    parser.add_argument("--sections", help=f"comma-separated: {', '.join(SECTIONS)}, or all "
                                           f"(default: {','.join(DEFAULT_SECTIONS)})")
    parser.add_argument("--repeats", type=int, help="timed calls per measurement (default: the preset's)")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"), help="markdown file to update")
    parser.add_argument("--no-write", action="store_true", help="print the tables, write nothing")
    parser.add_argument("--json", help="also write every raw result to this JSON file")
    parser.add_argument("--timeout", type=float, help="seconds per child measurement (default: the preset's)")
    parser.add_argument("--xla-flags", default="", help="extra XLA_FLAGS for every measurement, e.g. "
                        "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED")
    args = parser.parse_args(argv)
    use_repo_native_cache()  # the children build the native kernels once, as the sweep does

    presets = _bench_presets()
    if args.preset not in presets:
        raise SystemExit(f"error: unknown preset {args.preset!r}; valid presets: {', '.join(presets)}")
    preset = presets[args.preset]
    from pcal_jax.methods import METHODS

    methods = preset.methods
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        bad = [m for m in methods if m not in METHODS]
        if bad or not methods:
            raise SystemExit(f"error: unknown methods {', '.join(bad) or '(empty)'}; valid: {', '.join(METHODS)}")
    sections = DEFAULT_SECTIONS if not args.sections else (
        SECTIONS if args.sections.strip() == "all" else tuple(s.strip() for s in args.sections.split(",") if s.strip()))
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        raise SystemExit(f"error: unknown sections {', '.join(bad) or '(empty)'}; valid: {', '.join(SECTIONS)}, all")
    if args.repeats is not None and args.repeats < 1:
        raise SystemExit("error: --repeats must be >= 1")

    command = "python -m experiments.bench " + " ".join(shlex.quote(a) for a in argv)
    print(f"{command}\n{machine_line()}", flush=True)
    blocks, raw = {}, {}
    from pcal_jax import io

    for section in sections:
        print(f"[{section}]", flush=True)
        start = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="bench-") as dump:
            results = run_section(section, preset, methods, repeats=args.repeats, timeout=args.timeout, dump_dir=dump,
                                  xla_flags=args.xla_flags)
        raw[section] = results
        block = render_block(section, preset, results, command)
        blocks[f"{preset.name}:{section}"] = block
        print(block, flush=True)
        print(f"  ({section}: {time.perf_counter() - start:.0f} s)", flush=True)
        if not args.no_write:  # after every section: a long run killed later keeps what it measured
            path = Path(args.out)
            text = path.read_text() if path.exists() else "# Benchmarks\n"
            io.atomic_write_text(path, update_benchmarks_text(text, {f"{preset.name}:{section}": block},
                                                              order=block_order()))
        if args.json:
            io.atomic_write_json(args.json, raw)
    if not args.no_write:
        print(f"wrote {len(blocks)} block(s) to {args.out}")
    return 1 if any("error" in r for rs in raw.values() for r in rs) else 0


if __name__ == "__main__":
    sys.exit(main())
