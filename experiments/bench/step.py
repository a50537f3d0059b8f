"""The adaptation step: per method (step), vs batch and N_aug (scaling), over devices, and adapted MAE vs M."""

from __future__ import annotations

import functools
import json
import math
import os
import time
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from experiments.bench import lib
from experiments.bench.inputs import (BRANCH_BIAS, network_functions, network_variables, source_network,
                                      step_batch, step_network)
from experiments.bench.presets import (augmented_samples, required_work, task_config, task_preset,
                                       task_repeats)
from experiments.bench.profile import profile_breakdown
from experiments.bench.render import (WORK_LABEL, errors, fmt_mb, fmt_s, options_text, speedup, succeeded, table,
                                      work_text)
from experiments.bench.runner import Section, Worker
from experiments.bench.timing import (block, compare_outputs, compile_jitted, compile_lowered, device_peak_mb,
                                      interleaved_ab, median, peak_rss_mb,
                                      release_freed_heap, reset_peak_rss, running_peak_rss_mb, step_options, timed,
                                      xla_flops, xla_memory)
from pcal_jax import metrics
from pcal_jax.adapt import make_predict
from pcal_jax.data import DATA_PRESETS, load_split
from pcal_jax.model import make_model
from pcal_jax.protocols import PROTOCOLS, run_protocol

# ------------------------------------------------------------------------------ tasks


class StepProgram(NamedTuple):
    """A method's compiled ``adapt_step`` at a bench task's preset, and what calling it needs."""

    method: Any
    config: Any
    knobs: Any
    model: Any
    compiled: Any
    compile_s: float
    options: Dict[str, Any]
    batch: Any
    key: Any
    branches: Tuple[str, ...]
    states: Dict[str, Any]  # branch -> adapter state; the first branch's is made before the compile
    variables: Dict[str, Any]  # branch -> network variables
    networks: Dict[str, str]  # branch -> what the network is (``inputs.step_network``)
    rss_setup_mb: float  # peak RSS after the first state was made
    branch_state: Callable[[str], Any]  # makes (and records) a later branch's state

    @property
    def views_made(self) -> int:
        """Views the step makes per image: 2·N_aug when ours/tent give each loss its own (views.per_loss)."""
        return self.config.views.views_per_image if self.method.name in ("ours", "tent") else self.knobs.num_views

    def required_work(self, step_logs: Mapping[str, float]) -> List[Tuple[str, int]]:
        """The network work a call with these logs could not avoid (``presets.required_work``)."""
        return required_work(self.method.name, self.knobs.batch_size, self.views_made,
                             pseudo_label_rotations=self.knobs.pseudo_label_rotations,
                             stretch_taken=step_logs.get("stretch_views", 0.0) > 0)


def step_program(task: Mapping[str, Any]) -> StepProgram:
    """Compile ``task["method"]``'s step at the task's preset (one state per ``task["branches"]``
    is made lazily by ``branch_state``, so the first branch's stepping peak holds one state)."""
    preset = task_preset(task)
    config = task_config(preset, task)
    method = lib.get_method(task["method"])
    model = make_model(preset.model)
    height, width = model.config.resolution
    knobs = lib.knobs(config)
    branches = tuple(task.get("branches", ("none",)))
    batch = step_batch(method, knobs.batch_size, height, width)
    options = step_options(task.get("compiler_options", preset.step_compiler_options))
    adapter = lib.make_adapter(method, model, config, compiler_options=options)
    networks, variables, states = {}, {}, {}

    def branch_state(br):
        variables[br], networks[br] = step_network(model, preset.model, br)
        states[br] = adapter.init(variables[br])
        return states[br]

    branch_state(branches[0])
    rss_setup = peak_rss_mb()
    key = jax.random.PRNGKey(0)
    compiled, compile_s = compile_jitted(adapter.step, states[branches[0]], batch, key)
    return StepProgram(method, config, knobs, model, compiled, compile_s, options, batch, key, branches, states,
                       variables, networks, rss_setup, branch_state)


def task_step(task: Mapping[str, Any]) -> Dict[str, Any]:
    """One method's adapt_step (per branch), its required network work, optionally a profile."""
    prog = step_program(task)
    method, config, knobs, model = prog.method, prog.config, prog.knobs, prog.model
    compiled, batch, key, branches, states = prog.compiled, prog.batch, prog.key, prog.branches, prog.states
    height, width = model.config.resolution
    b, n = knobs.batch_size, knobs.num_views
    repeats = task_repeats(task, task_preset(task))
    options = prog.options
    out: Dict[str, Any] = {"method": method.name, "B": b, "N": n, "views_per_loss": knobs.views_per_loss,
                           "network_dtype": knobs.network_dtype,
                           "M": knobs.num_points,
                           "resolution": [height, width], "compile_s": prog.compile_s, "compiler_options": options,
                           "xla_memory": xla_memory(compiled), "rss_after_setup_mb": prog.rss_setup_mb,
                           "rss_after_compile_mb": peak_rss_mb()}
    logs = {}
    # Each branch's first call gets its own stepping peak (compiled program, states, batch, XLA's
    # buffers), without the compiler's transient peak, which ``rss_after_compile_mb`` keeps.
    release_freed_heap()  # the compiler's freed heap is not the step's memory
    running_peaks = {}
    for br in branches:  # the first call after a compile is never timed
        if br not in states:
            prog.branch_state(br)
        running = reset_peak_rss()
        updated, step_logs = block(compiled(states[br], batch, key))
        if running:
            running_peaks[br] = running_peak_rss_mb()
        del updated
        logs[br] = {k: float(v) for k, v in step_logs.items()}
    out["logs"] = logs
    out["networks"] = prog.networks
    # The step's own peaks (before any network-alone function is compiled or run here).
    out["step_peak_rss_mb"] = max([out["rss_after_compile_mb"], peak_rss_mb(), *running_peaks.values()])
    if running_peaks:
        out["step_running_peak_rss_mb"] = running_peaks

    work_by_branch = {br: prog.required_work(logs[br]) if task.get("network", True) else [] for br in branches}
    unique = sorted({item for work in work_by_branch.values() for item in work})
    # The initial state's parameters, and its frozen reference's, are the first branch's variables.
    params = prog.variables[branches[0]]["params"]
    # In the step's dtype: a bfloat16 step's overhead is over its network alone in bfloat16.
    nets = network_functions(model, prog.variables[branches[0]], dtype=knobs.network_dtype)
    net_compiled, net_args = {}, {}
    rng = np.random.default_rng(0)
    for kind, nb in unique:
        images = jnp.asarray(rng.uniform(size=(nb, height, width, 3)).astype(np.float32))
        net_args[(kind, nb)] = (params, images)
        # The network alone is compiled as the step is: the overhead compares like with like.
        net_compiled[(kind, nb)], _ = compile_jitted(nets[kind], params, images, options=options)
        block(net_compiled[(kind, nb)](params, images))

    step_times: Dict[str, List[float]] = {br: [] for br in branches}
    net_times: Dict[Tuple[str, int], List[float]] = {k: [] for k in unique}
    for _ in range(repeats):  # interleaved: load drifts affect step and network alike
        for br in branches:
            step_times[br].append(timed(compiled, states[br], batch, key))
        for k in unique:
            net_times[k].append(timed(net_compiled[k], *net_args[k]))
    out["step_s"] = {br: step_times[br] for br in branches}
    out["step_median_s"] = {br: median(step_times[br]) for br in branches}
    out["network_s"] = {f"{kind}@{nb}": median(ts) for (kind, nb), ts in net_times.items()}
    out["required_work"] = {br: [f"{kind}@{nb}" for kind, nb in work] for br, work in work_by_branch.items()}
    out["required_s"] = {br: float(sum(median(net_times[k]) for k in work)) if work else 0.0
                         for br, work in work_by_branch.items()}
    out["samples"] = augmented_samples(method.name, b, prog.views_made)
    if task.get("profile"):
        br = branches[0]
        out["profile_ms"] = profile_breakdown(compiled, (states[br], batch, key), reps=1 if repeats <= 2 else 2)
    out["device_peak_mb"] = device_peak_mb()
    return out


def worker_step(task: Mapping[str, Any]) -> Worker:
    """A worker (``runner.run_interleaved``) timing a method's step per branch (timers
    ``step:<branch>``) and the network's fwd+bwd at the step's batch under the step's XLA options
    (``xla:fwdbwd``); each called once, untimed, first."""
    prog = step_program(task)
    logs = {}
    for br in prog.branches:
        if br not in prog.states:
            prog.branch_state(br)
        _, step_logs = block(prog.compiled(prog.states[br], prog.batch, prog.key))
        logs[br] = {k: float(v) for k, v in step_logs.items()}
    timers = {f"step:{br}": functools.partial(timed, prog.compiled, prog.states[br], prog.batch, prog.key)
              for br in prog.branches}
    b = prog.knobs.batch_size
    height, width = prog.model.config.resolution
    variables = prog.variables[prog.branches[0]]
    images = jnp.asarray(np.random.default_rng(0).uniform(size=(b, height, width, 3)).astype(np.float32))
    net = network_functions(prog.model, variables, dtype=prog.knobs.network_dtype)["fwdbwd"]
    net_compiled, _ = compile_jitted(net, variables["params"], images, options=prog.options)
    block(net_compiled(variables["params"], images))
    timers["xla:fwdbwd"] = functools.partial(timed, net_compiled, variables["params"], images)
    work = {br: [f"{kind}@{nb}" for kind, nb in prog.required_work(logs[br])] for br in prog.branches}
    return Worker(timers, {"method": prog.method.name, "B": b, "N": prog.knobs.num_views,
                           "resolution": [height, width], "compile_s": prog.compile_s,
                           "compiler_options": prog.options, "logs": logs, "networks": prog.networks,
                           "required_work": work, "network_dtype": prog.knobs.network_dtype,
                           "fwdbwd_flops": xla_flops(net_compiled)})


def _plain_step(method, preset, config, *, compiler_options=None, size=None):
    """(adapter, state, batch, key) of ``method``'s step at the preset's network and size: random
    weights biased so ours' stretch branch is not taken (``BRANCH_BIAS["none"]``), a rendered
    target batch, key 0. ``compiler_options``: ``make_adapter``'s (None: the project's).
    ``size``: ``(H, W)`` of the images instead of the network's resolution (it is fully
    convolutional)."""
    model = make_model(preset.model)
    height, width = model.config.resolution if size is None else size
    batch = step_batch(method, lib.knobs(config).batch_size, height, width)
    adapter = lib.make_adapter(method, model, config, compiler_options=compiler_options)
    state = adapter.init(network_variables(model, depth_bias=BRANCH_BIAS["none"]))
    return adapter, state, batch, jax.random.PRNGKey(0)


def task_devices(task: Mapping[str, Any]) -> Dict[str, Any]:
    """A method's step on one device vs data-parallel over D devices (batch axis sharded);
    ``task["size"]``: ``(H, W)`` images instead of the network's resolution."""
    preset = task_preset(task)
    config = task_config(preset, task)
    knobs = lib.knobs(config)
    devices = jax.devices()
    d = int(task["devices"])
    if len(devices) < d:
        raise RuntimeError(f"{d} devices requested, {len(devices)} visible")
    if knobs.batch_size % d:
        raise ValueError(f"batch {knobs.batch_size} is not divisible by {d} devices")
    method = lib.get_method(task.get("method", "ours"))
    size = tuple(task["size"]) if task.get("size") else None
    adapter, state, batch, key = _plain_step(method, preset, config, size=size)
    repeats = task_repeats(task, preset)

    # Uncommitted, so on the default device (devices[0]) and the very program every other
    # caller compiles: committing them changes the lowered module and its cache key.
    single = (state, batch, key)
    c_single, compile_single = compile_jitted(adapter.step, *single)
    out_single = block(c_single(*single))
    mesh = Mesh(np.asarray(devices[:d]), ("data",))
    replicated, sharded = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    args = (jax.device_put(state, replicated),
            {k: jax.device_put(v, sharded) for k, v in batch.items()},
            jax.device_put(key, replicated))
    c_multi, compile_multi = compile_jitted(adapter.step, *args)
    out_multi = block(c_multi(*args))
    t_single, t_multi = [], []
    for _ in range(repeats):
        t_single.append(timed(c_single, *single))
        t_multi.append(timed(c_multi, *args))
    return {"method": method.name, "devices": d, "B": knobs.batch_size, "N": knobs.num_views,
            "single_s": median(t_single),
            "sharded_s": median(t_multi), "compile_single_s": compile_single, "compile_sharded_s": compile_multi,
            **compare_outputs(out_single, out_multi), **compare_steps(out_single, out_multi, knobs.learning_rate),
            "platform": devices[0].platform}


def compare_steps(a, b, learning_rate: float) -> Dict[str, float]:
    """How two ``(state, logs)`` step outputs differ, on the scales that matter.

    loss_rel_diff: of the loss; grad_rel_diff: of Adam's first moment (after one step
    ``(1 − β₁) g``, i.e. the gradient) relative to the largest gradient entry; param_diff_lr:
    largest parameter difference in units of the learning rate. (Adam's first step moves
    every parameter by ≈ ±lr · g / (|g| + ε), so entries whose gradient is float noise near
    ε = 1e-8 move by a noisy fraction of lr: compare parameters on that scale, not relatively.)
    """
    (sa, la), (sb, lb) = a, b
    loss_a, loss_b = float(la["loss"]), float(lb["loss"])
    mus_a, mus_b = lib.first_moments(sa), lib.first_moments(sb)
    scale = max((float(np.max(np.abs(m))) for m in mus_a if m.size), default=0.0)
    grad = max((float(np.max(np.abs(x - y))) for x, y in zip(mus_a, mus_b) if x.size), default=0.0)
    params = max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                 for x, y in zip(jax.tree_util.tree_leaves(lib.state_params(sa)),
                                 jax.tree_util.tree_leaves(lib.state_params(sb))))
    return {"loss_rel_diff": abs(loss_a - loss_b) / max(abs(loss_a), 1e-30),
            "grad_rel_diff": grad / scale if scale > 0 else grad, "param_diff_lr": params / learning_rate}


def task_adapt(task: Mapping[str, Any]) -> Dict[str, Any]:
    """ours, online protocol on the target split with M points per cloud: adapted MAE."""
    preset = task_preset(task)
    model = make_model(preset.model)
    variables, source = source_network(preset.model)
    data_name = task.get("data", preset.model)
    split, _ = load_split(DATA_PRESETS[data_name], "target", progress=False)
    if task.get("scenes"):
        keep = np.isin(split.scene_ids, split.scenes()[: int(task["scenes"])])
        split = split.subset(np.flatnonzero(keep))
    m = int(task["M"])
    config = lib.with_knobs(preset.adapt, num_points=m, knn_chunk=min(lib.knobs(preset.adapt).knn_chunk, m))
    start = time.perf_counter()
    adapter = lib.make_adapter(lib.get_method("ours"), model, config)
    result = run_protocol(adapter.step, make_predict(model), adapter.init(variables), split.images, split.scene_ids,
                          PROTOCOLS["online"], config, seed=0)
    wall = time.perf_counter() - start
    gts = split.depths[result.eval_indices]
    adapted = metrics.aggregate(metrics.batch_depth_metrics(result.predictions, gts))
    forward, size = network_functions(model, variables)["fwd"], lib.knobs(config).batch_size
    before = np.concatenate([np.asarray(forward(variables["params"], jnp.asarray(split.images[i:i + size])))
                             for i in range(0, len(split.images), size)])
    source_scores = metrics.aggregate(metrics.batch_depth_metrics(before[result.eval_indices], gts))
    return {"M": m, "mae": adapted["MAE"], "mae_before": source_scores["MAE"],
            "delta1": adapted["delta1"], "steps": len(result.logs), "skipped": int(result.state.skipped), "wall_s": wall,
            "images": int(len(split.images)), "network": source, "data": f"target split of data preset {data_name!r}"}


def task_compile(task: Mapping[str, Any]) -> Dict[str, Any]:
    """A method's step from one lowering compiled with each of ``COMPILE_VARIANTS``: compile
    seconds each, then the compiled steps timed alternately (XLA options change compile time
    and the kernels, not the program)."""
    preset = task_preset(task)
    config = task_config(preset, task)
    method = lib.get_method(task["method"])
    # Options {}: each variant's options go to compile() of the one lowering instead.
    adapter, state, batch, key = _plain_step(method, preset, config, compiler_options={})
    lowered = adapter.step.lower(state, batch, key)
    project = step_options(preset.step_compiler_options)
    compiled, compile_s, options = {}, {}, {}
    for name, changes in COMPILE_VARIANTS:
        options[name] = {**project, **changes}
        start = time.perf_counter()
        compiled[name] = compile_lowered(lowered, options[name])
        compile_s[name] = time.perf_counter() - start
    row = interleaved_ab(compiled, (state, batch, key), task_repeats(task, preset))
    return {"method": method.name, "compile_s": compile_s, "options": options,
            "step_s": {name: row[f"{name}_s"] for name in compiled}, "rel_diff": row["rel_diff"]}


# (name, changes to the project's step options); the first is the reference of the ratios.
COMPILE_VARIANTS = (("O3", {"xla_backend_optimization_level": 3}), ("project", {}),
                    ("no fusion emitters", {"xla_cpu_use_fusion_emitters": False}))

WORKERS = {"step": worker_step}
TASKS = {"step": task_step, "devices": task_devices, "adapt": task_adapt, "compile": task_compile}

# ------------------------------------------------------------------------------ plans


def plan_step(preset, methods, base):
    out = []
    for m in methods:
        task = {**base, "kind": "step", "method": m}
        if m in ("ours", "tent"):
            task["branches"] = ["none", "stretch"]
        if m == "ours":
            task["profile"] = True
        out.append((task, {}))
        if m == "ours" and preset.per_loss_step:
            # The official step's work: each loss on its own view (beside the shared-view step).
            out.append(({**base, "kind": "step", "method": m, "branches": ["none", "stretch"],
                         "overrides": {"views_per_loss": True}}, {}))
        if m == "ours" and preset.mixed_precision_step:
            out.append(({**base, "kind": "step", "method": m, "branches": ["none", "stretch"],
                         "overrides": {"network_dtype": "bfloat16"}}, {}))
    return out


def plan_vs_torch(preset, methods, base):
    # ours' two branches and XLA's fwd+bwd in one worker, PyTorch's in the other, timed in turn.
    return [({**base, "kind": "step", "method": "ours", "branches": ["none", "stretch"]}, {}),
            ({**base, "kind": "torch"}, {})]


def plan_scaling(preset, methods, base):
    knobs = lib.knobs(preset.adapt)
    ours = {**base, "kind": "step", "method": "ours", "network": False}
    out = [({**ours, "axis": "B", "overrides": {"batch_size": b}}, {}) for b in preset.scaling_batches]
    for n in preset.scaling_views:
        if n == knobs.num_views and knobs.batch_size in preset.scaling_batches:
            continue  # the (B, N_aug) point already on the batch line
        out.append(({**ours, "axis": "N", "overrides": {"num_views": n}}, {}))
    return out


def plan_devices(preset, methods, base):
    # The batch must split evenly over every device count measured.
    b = math.lcm(*preset.devices)
    b = b * -(-lib.knobs(preset.adapt).batch_size // b)
    # gt_training is the control: a loss without discrete selections (kNN, splat rounding).
    return [({**base, "kind": "devices", "devices": d, "method": m, "overrides": {"batch_size": b}},
             {"XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={d}").strip()})
            for m in ("ours", "gt_training") for d in preset.devices]


def plan_compile(preset, methods, base):
    return [({**base, "kind": "compile", "method": m}, {}) for m in methods]


def plan_adapt(preset, methods, base):
    return [({**base, "kind": "adapt", "M": m}, {}) for m in preset.subsample_points]


# ------------------------------------------------------------------------------ tables


def _networks_note(results: Sequence[Mapping[str, Any]]) -> str:
    """' Network: …' naming the weights the steps ran with (``step_network``), '' if unrecorded."""
    names = {text for r in results for text in r.get("networks", {}).values()}
    # "X" and "X, depths × 0.5 for the stretch branch": the second says both.
    names = sorted(n for n in names if not any(other != n and other.startswith(n) for other in names))
    return f" Network: {'; '.join(names)} (`bench.inputs.step_network`)." if names else ""


def _options_note(results: Sequence[Mapping[str, Any]]) -> str:
    """' Steps compiled with XLA options ...' when any step was (``compiler_options``)."""
    used = sorted({json.dumps(r.get("compiler_options") or {}, sort_keys=True) for r in results} - {"{}"})
    if not used:
        return ""
    text = "; ".join(", ".join(f"`{k}={v}`" for k, v in json.loads(u).items()) for u in used)
    return f" Steps and their network-alone programs compiled with {text} (`adapt.step_compiler_options()`)."


def render_step(results: Sequence[Mapping[str, Any]], preset) -> str:
    ok = succeeded(results)
    rows = []
    for r in ok:
        for br, median_s in r["step_median_s"].items():
            req = r.get("required_s", {}).get(br) or 0.0
            stretch = r["logs"].get(br, {}).get("stretch_views")
            name = r["method"] + (f" (stretch {'taken' if stretch and stretch > 0 else 'not taken'}"
                                  f"{', a view per loss' if r.get('views_per_loss') else ''}"
                                  f"{', bfloat16' if r.get('network_dtype') == 'bfloat16' else ''})"
                                  if r["method"] in ("ours", "tent") else "")
            rows.append([
                name, fmt_s(median_s), fmt_s(median_s / max(r["samples"], 1)), f"{r['compile_s']:.1f} s",
                fmt_mb((r.get("step_running_peak_rss_mb") or {}).get(br)),
                fmt_mb(r.get("step_peak_rss_mb", r["peak_rss_mb"])), fmt_mb(r["xla_memory"].get("temp_mb")),
                work_text(r.get("required_work", {}).get(br, [])), fmt_s(req) if req else "—",
                f"{median_s / req:.2f}" if req else "—",
            ])
    header = ["method", "adapt_step / call", "/ augmented sample", "compile", "peak RSS, stepping",
              "peak RSS, with compile", "XLA temp", "required network work", "required time",
              "overhead (step / required)"]
    knobs = lib.knobs(preset.adapt)
    text = (f"Batch B = {knobs.batch_size}, N_aug = {knobs.num_views}, M = {knobs.num_points} points per cloud, "
            f"kNN chunk {knobs.knn_chunk}; medians of {preset.repeats} calls after the first; network and step "
            f"timed interleaved in the same process. Samples per step: B·(1 + N_aug) for ours/tent/photometric, "
            f"B otherwise. Peak RSS: *stepping*, the branch's first call (the compiler's freed heap returned "
            f"first); *with compile*, the compiler's included; XLA temp: the step's temporary buffers."
            + _networks_note(ok)
            + _options_note(ok) + "\n\n" + table(header, rows))
    nets = [r for r in ok if r.get("network_s")]
    if nets:
        seen: Dict[str, float] = {}
        for r in nets:
            for k, v in r["network_s"].items():
                seen.setdefault(k, v)

        def order(item):
            kind, nb = item[0].split("@")
            return kind, int(nb)

        net_rows = [[WORK_LABEL[k.split("@")[0]], k.split("@")[1], fmt_s(v), fmt_s(v / int(k.split("@")[1]))]
                    for k, v in sorted(seen.items(), key=order)]
        text += "\n\nThe network alone (first child that needed each shape):\n\n" + table(
            ["evaluation", "batch", "time", "per image"], net_rows)
    for r in (r for r in ok if r.get("profile_ms")):
        total = sum(r["profile_ms"].values())
        prow = [[k, f"{v:.0f} ms", f"{100 * v / total:.0f} %"]
                for k, v in sorted(r["profile_ms"].items(), key=lambda kv: -kv[1])]
        text += (f"\n\nWhere the time of `{r['method']}`'s step goes (XLA profile, exclusive time of each "
                 f"thunk attributed to the source file/function that emitted it; sums thread time, so it can "
                 f"exceed the wall time when thunks run concurrently):\n\n"
                 + table(["part", "time / call", "share"], prow))
    return text + errors(results)


def _round_ratios(num: Sequence[float], den: Sequence[float], factor: float = 1.0) -> str:
    """Median and range over rounds of num[r] / (factor · den[r]), e.g. ``0.93 (0.90–0.97)``."""
    ratios = np.asarray(num, np.float64) / (factor * np.asarray(den, np.float64))
    return f"{np.median(ratios):.2f} ({ratios.min():.2f}–{ratios.max():.2f})"


def render_vs_torch(results, preset) -> str:
    ok = succeeded(results)
    steps = [r for r in ok if "step:none" in r.get("times", {})]
    torch_runs = [r for r in ok if r.get("task", {}).get("kind") == "torch"]
    if not steps or not torch_runs:
        return "Not measured." + "".join(f" {r['skipped']}." for r in ok if r.get("skipped")) + errors(results)
    step, torch = steps[0], torch_runs[0]
    st, tt = step["times"], torch["times"]
    if not tt:
        return f"Not measured: {torch.get('skipped', 'no PyTorch timers')}." + errors(results)
    layout = min(tt, key=lambda name: median(tt[name]))  # the faster layout, by its median
    ref = tt[layout]
    rounds = len(ref)
    flops = step.get("fwdbwd_flops")

    def gflops(ts):  # the fwd+bwd's achieved rate, by XLA's count of its operations (the same work in both)
        return f"{flops / median(ts) / 1e9:.0f}" if flops else "—"

    rows = []
    for br in step["required_work"]:
        taken = step["logs"][br].get("stretch_views", 0.0) > 0
        ts = st[f"step:{br}"]
        rows.append([f"{step['method']} step (stretch {'taken' if taken else 'not taken'})",
                     work_text(step["required_work"][br]), fmt_s(median(ts)), "—", _round_ratios(ts, ref, 2.0),
                     _round_ratios(ts, st["xla:fwdbwd"], 2.0)])
    b = step["B"]
    rows.append([f"XLA fwd+bwd({b}), the step's options", "—", fmt_s(median(st["xla:fwdbwd"])),
                 gflops(st["xla:fwdbwd"]), _round_ratios(st["xla:fwdbwd"], ref, 2.0), "0.50"])
    for name in tt:
        rows.append([f"oneDNN fwd+bwd({torch['batch']}), {name.split(':')[1]}", "—", fmt_s(median(tt[name])),
                     gflops(tt[name]), _round_ratios(tt[name], ref, 2.0), _round_ratios(tt[name], st["xla:fwdbwd"], 2.0)])
    return (f"`{step['method']}`'s step (B = {b}, N_aug = {step['N']}, {step['resolution'][0]}×"
            f"{step['resolution'][1]}) and the UNet's fwd+bwd in PyTorch {torch['torch_version']} "
            f"({torch['threads']} threads, eval BatchNorm), two live processes timed in turn: {rounds} "
            f"round{'s' if rounds != 1 else ''} of one call each (`bench.runner.run_interleaved`). Ratios are "
            f"taken within a round; median (range) over rounds. Reference: oneDNN's faster layout, "
            f"{layout.split(':')[1]}. GFLOP/s: XLA's count of the fwd+bwd"
            + (f" ({flops / 1e9:.0f} GFLOP)" if flops else "") + " over its median time.\n\n"
            + table(["measured", "required network work", "time (median)", "GFLOP/s", "/ (2 × oneDNN fwd+bwd)",
                     "/ (2 × XLA fwd+bwd)"], rows)
            + errors(results))


def render_scaling(results, preset) -> str:
    ok = succeeded(results)
    knobs = lib.knobs(preset.adapt)
    text = ""
    for axis, label in (("B", "batch size B"), ("N", "N_aug")):
        sel = [r for r in ok if r.get("axis") == axis]
        if axis == "N":  # the preset's own (B, N_aug) point, measured on the batch line
            sel += [r for r in ok if r.get("axis") == "B" and r["B"] == knobs.batch_size and r["N"] == knobs.num_views]
        if not sel:
            continue
        sel.sort(key=lambda r: r[axis])
        xs = np.asarray([r["B"] * (1 + r["N"]) for r in sel], np.float64)
        ys = np.asarray([r["step_median_s"]["none"] for r in sel], np.float64)
        fit = ""
        if len(sel) >= 2:
            slope, intercept = np.polyfit(xs, ys, 1)
            resid = float(np.max(np.abs(slope * xs + intercept - ys) / ys))
            fit = (f"\n\nLinear fit in samples S = B·(1 + N_aug): t ≈ {intercept:.2f} s + {slope * 1e3:.1f} ms · S "
                   f"(largest relative residual {100 * resid:.0f} %).")
        rows = [[r["B"], r["N"], r["B"] * (1 + r["N"]), fmt_s(r["step_median_s"]["none"]),
                 fmt_s(r["step_median_s"]["none"] / (r["B"] * (1 + r["N"]))), f"{r['compile_s']:.1f} s",
                 fmt_mb(r["peak_rss_mb"])] for r in sel]
        text += (f"\n\n`ours` vs {label}:\n\n" + table(
            ["B", "N_aug", "samples", "step", "per sample", "compile", "peak RSS"], rows) + fit)
    return text.strip() + errors(results)


def render_devices(results, preset) -> str:
    ok = succeeded(results)
    rows = [[r["method"], r["devices"], r["platform"], fmt_s(r["single_s"]), fmt_s(r["sharded_s"]),
             speedup(r["single_s"], r["sharded_s"]), f"{r['loss_rel_diff']:.1e}", f"{r['grad_rel_diff']:.1e}",
             f"{r['param_diff_lr']:.1e}"]
            for r in ok]
    b = ok[0]["B"] if ok else lib.knobs(preset.adapt).batch_size
    text = (f"B = {b}: the same jitted step on one device and with the batch axis sharded over D "
            f"devices (`NamedSharding(mesh, P('data'))`, state replicated); XLA's SPMD partitioner inserts "
            f"the gradient all-reduce. On CPU the devices are `--xla_force_host_platform_device_count=D` "
            f"virtual devices sharing this machine's cores. Differences sharded vs one device: of the loss "
            f"(relative), of the gradient (Adam's first moment, relative to its largest entry), of the new "
            f"parameters in units of the learning rate (Adam's first step normalises every gradient entry, "
            f"so entries that are float noise near ε move by a noisy fraction of lr). `gt_training` is the "
            f"control: a loss without discrete choices; ours' kNN selections and splat rounding turn "
            f"last-bit differences of the per-device convolutions into small gradient differences.\n\n"
            + table(["method", "devices", "platform", "1 device", "sharded", "speed-up", "loss rel Δ",
                     "gradient rel Δ", "params Δ / lr"], rows))
    return text + errors(results)


def render_adapt(results, preset) -> str:
    ok = sorted(succeeded(results), key=lambda r: r["M"])
    rows = [[r["M"], f"{r['mae_before']:.4f}", f"{r['mae']:.4f}", f"{100 * (r['mae'] / r['mae_before'] - 1):+.1f} %",
             r["steps"], r["skipped"], fmt_s(r["wall_s"])] for r in ok]
    note = (f"`ours`, online protocol (reset per scene, one epoch, evaluate after), {ok[0]['images']} images; "
            f"network: {ok[0]['network']}; {ok[0]['data']}.\n\n") if ok else ""
    return note + table(["M", "MAE before", "MAE adapted", "change", "steps", "skipped", "wall"], rows) + errors(results)


def render_compile(results, preset) -> str:
    ok = succeeded(results)
    names = [name for name, _ in COMPILE_VARIANTS]
    ref = names[0]

    def cells(seconds, fmt):  # each variant's figure, the others with their ratio to the reference
        return [fmt(seconds[n]) + ("" if n == ref else f" ({seconds[n] / seconds[ref]:.2f}×)") for n in names]

    rows = [[r["method"], *cells(r["compile_s"], lambda x: f"{x:.1f} s"), *cells(r["step_s"], fmt_s),
             f"{r['rel_diff']:.1e}"] for r in ok]
    text = ""
    if ok:
        text = (f"Each method's step lowered once and compiled with the project's step options "
                f"{options_text(ok[0]['options']['project'], '(none)')} and with one of them changed: "
                + "; ".join(f"{n}: {', '.join(f'`{k}={v}`' for k, v in c.items()) or 'as is'}" for n, c in COMPILE_VARIANTS)
                + ". Compile seconds of each, then the steps timed alternately (medians); ratios against "
                f"{ref}. Difference: max |Δ| of the outputs / max |output| (ours' discrete choices amplify "
                f"last-bit differences of other kernels).\n\n")
    return text + table(["method"] + [f"compile, {n}" for n in names] + [f"step, {n}" for n in names]
                        + ["difference"], rows) + errors(results)


STUDIES = {
    "step": Section("adapt_step per method, the network alone, overhead", plan_step, render_step),
    "compile": Section("compile time and step time under XLA options", plan_compile, render_compile),
    "scaling": Section("scaling with batch size and N_aug", plan_scaling, render_scaling),
    "vs_torch": Section("the step beside PyTorch/oneDNN's forward+backward, timed in turn", plan_vs_torch,
                        render_vs_torch, interleaved=True),
    "devices": Section("data-parallel scaling (jax.sharding)", plan_devices, render_devices),
    "adapt": Section("adapted MAE vs M", plan_adapt, render_adapt),
}
