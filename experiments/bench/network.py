"""The network alone: XLA flags and variants (xla), PyTorch (torch), max-pool forms (maxpool),
YNNPACK fusions (ynn), rematerialisation (remat)."""

from __future__ import annotations

import os
import re
import time
from collections import Counter
from pathlib import Path
from typing import Any, Dict, List, Mapping, NamedTuple, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import lib
from experiments.bench.inputs import BRANCH_BIAS, network_functions, network_variables, rendered_batch
from experiments.bench.presets import BenchPreset, task_preset, task_repeats
from experiments.bench.render import errors, fmt_mb, fmt_s, options_text, render_each, speedup, succeeded, table
from experiments.bench.runner import Section, Worker, one_task
from experiments.bench.timing import (block, compile_jitted, compile_lowered, interleaved_ab, median, median_time,
                                      step_options, xla_memory)
from pcal_jax import convert
from pcal_jax import model as model_lib


class NetworkBench(NamedTuple):
    """What every network-alone study starts from: the preset's UNet, random weights, one image."""

    preset: BenchPreset
    model: Any
    variables: dict
    repeats: int
    image: np.ndarray  # (1, H, W, 3)

    def images(self, batch: int):
        return jnp.asarray(np.repeat(self.image, batch, axis=0))


def network_bench(task: Mapping[str, Any], *, fewer_repeats: bool = False) -> NetworkBench:
    preset = task_preset(task)
    model = model_lib.make_model(preset.model)
    image, _ = rendered_batch(1, *model.config.resolution, seed=500)
    return NetworkBench(preset, model, network_variables(model, depth_bias=BRANCH_BIAS["none"]),
                        task_repeats(task, preset, fewer=fewer_repeats), image)


def max_pool_reduce_window(x):
    """The 3×3 stride-1 max as XLA's reduce-window (the ``maxpool_reduce_window`` variant).

    The form ``model.max_pool_3x3`` replaces: same values and gradient (first maximum per
    window), but its gradient on CPU is a select-and-scatter.
    """
    return nn.max_pool(x, (3, 3), strides=(1, 1), padding=((1, 1), (1, 1)))


# ------------------------------------------------------------------------------ tasks


def task_network(task: Mapping[str, Any]) -> Dict[str, Any]:
    """The network alone (fwd, fwd+bwd) under this process's XLA flags and a variant."""
    variant = task.get("variant", "baseline")
    if variant == "maxpool_reduce_window":
        model_lib.max_pool_3x3 = max_pool_reduce_window  # looked up when the UNet is traced
    bench = network_bench(task, fewer_repeats=True)
    params = bench.variables["params"]
    nets = network_functions(bench.model, bench.variables, dtype="bfloat16" if variant == "bf16" else "float32")
    rows = []
    kinds = Counter()
    for nb in task.get("batches", bench.preset.network_batches):
        images = bench.images(nb)
        row = {"batch": nb}
        for kind in ("fwd", "fwdbwd"):
            compiled, compile_s = compile_jitted(nets[kind], params, images)
            result = block(compiled(params, images))
            row[f"{kind}_s"], row[f"{kind}_compile_s"] = median_time(compiled, (params, images), bench.repeats), compile_s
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


TORCH_MISSING = "torch is not installed (pip install torch==2.13.0 for the CPU build)"


def _torch_unet(preset: BenchPreset):
    """(torch, the preset's UNet in PyTorch with non-trivial eval-mode BatchNorm statistics), or
    None without torch (an optional extra)."""
    try:
        import torch  # lazy: torch is an optional extra

        from experiments.bench import torch_unet  # lazy: torch is an optional extra
    except ImportError:
        return None
    torch.manual_seed(0)
    # eval: BatchNorm with running statistics, as adaptation runs; non-trivial ones, so the
    # comparison with Flax exercises them.
    cfg = model_lib.make_model(preset.model).config
    return torch, torch_unet.randomize_batch_norm(torch_unet.torch_unet(cfg)).eval()


def _memory_format(torch, layout: str):
    return torch.channels_last if layout == "channels_last" else torch.contiguous_format


def _torch_calls(torch, net, x, layout: str):
    """(fwd, fwdbwd) closures of ``net`` on ``x`` in ``layout`` (nchw | channels_last); the
    gradient is of the summed output, as the Flax network-alone programs take it. ``net`` is
    converted in place: a caller switching layouts converts it back (``_memory_format``)."""
    fmt = _memory_format(torch, layout)
    m, xin = net.to(memory_format=fmt), x.to(memory_format=fmt)

    def fwd():
        with torch.no_grad():
            return m(xin)

    def fwdbwd():
        m.zero_grad(set_to_none=True)
        out = m(xin).sum()
        out.backward()
        return out

    return fwd, fwdbwd


def _torch_input(torch, batch: int, resolution) -> Any:
    return torch.rand(batch, 3, *resolution, generator=torch.Generator().manual_seed(1))


def task_torch(task: Mapping[str, Any]) -> Dict[str, Any]:
    """PyTorch UNet (same weights as the Flax one) fwd and fwd+bwd, NCHW and channels_last."""
    preset = task_preset(task)
    built = _torch_unet(preset)
    if built is None:
        return {"skipped": TORCH_MISSING}
    torch, net = built
    model = model_lib.make_model(preset.model)
    cfg = model.config
    height, width = cfg.resolution
    # Timings first, before JAX or the renderer (Embree's worker threads) have run in this
    # process: their idle thread pools otherwise compete with OpenMP's.
    repeats = task_repeats(task, preset, fewer=True)
    rows = []
    for nb in task.get("batches", preset.torch_batches):
        x = _torch_input(torch, nb, cfg.resolution)
        for layout in ("nchw", "channels_last"):
            row = {"batch": nb, "layout": layout}
            for name, fn in zip(("fwd", "fwdbwd"), _torch_calls(torch, net, x, layout)):
                fn()  # warm-up (oneDNN primitive creation)
                times = []
                for _ in range(repeats):
                    start = time.perf_counter()
                    fn()
                    times.append(time.perf_counter() - start)
                row[f"{name}_s"] = median(times)
            rows.append(row)
    net = net.to(memory_format=torch.contiguous_format)
    variables, _, _ = convert.import_pano3d_state_dict(net.state_dict(), config=cfg)
    images_np, _ = rendered_batch(1, height, width, seed=600)
    flax_out = np.asarray(model.apply(variables, jnp.asarray(images_np), train=False))
    with torch.no_grad():
        torch_out = net(torch.from_numpy(images_np).permute(0, 3, 1, 2).contiguous()).numpy()
    return {"torch_version": torch.__version__, "threads": torch.get_num_threads(), "rows": rows,
            "max_abs_diff_vs_flax": float(np.max(np.abs(flax_out - torch_out))),
            "output_scale": float(np.max(np.abs(flax_out)))}


def worker_torch(task: Mapping[str, Any]) -> Worker:
    """A worker (``runner.run_interleaved``) timing the PyTorch UNet's fwd+bwd at ``task["batch"]``
    (default: the preset's adaptation batch) in both layouts: timers ``torch:<layout>``.

    Without torch it has no timers and its info says why."""
    preset = task_preset(task)
    built = _torch_unet(preset)
    if built is None:
        return Worker({}, {"skipped": TORCH_MISSING})
    torch, net = built
    batch = int(task.get("batch", lib.knobs(preset.adapt).batch_size))
    x = _torch_input(torch, batch, model_lib.make_model(preset.model).config.resolution)
    timers = {}
    for layout in ("nchw", "channels_last"):
        _, fwdbwd = _torch_calls(torch, net, x, layout)
        fwdbwd()  # warm-up (oneDNN primitive creation)

        def timer(fn=fwdbwd, layout=layout):
            net.to(memory_format=_memory_format(torch, layout))  # untimed: the other layout's timer converted it
            start = time.perf_counter()
            fn()
            return time.perf_counter() - start

        timers[f"torch:{layout}"] = timer
    return Worker(timers, {"torch_version": torch.__version__, "threads": torch.get_num_threads(), "batch": batch})


def task_maxpool(task: Mapping[str, Any]) -> Dict[str, Any]:
    """The network's fwd+bwd with ``model.max_pool_3x3`` vs XLA's reduce-window max, interleaved.

    Both programs are compiled in this one process (the pool is looked up when the UNet is
    traced) and timed alternately, so load drifts hit both alike; the gradients must agree.
    """
    bench = network_bench(task)
    params = bench.variables["params"]
    slices = model_lib.max_pool_3x3
    rows = []
    for nb in task.get("batches", bench.preset.network_batches):
        images = bench.images(nb)
        compiled = {}
        for name, pool in (("reduce_window", max_pool_reduce_window), ("slices", slices)):
            model_lib.max_pool_3x3 = pool
            try:
                nets = network_functions(bench.model, bench.variables)
                compiled[name], _ = compile_jitted(nets["fwdbwd"], params, images)
            finally:
                model_lib.max_pool_3x3 = slices
        row = interleaved_ab(compiled, (params, images), bench.repeats)
        rows.append({"batch": nb, "grad_rel_diff": row.pop("rel_diff"), **row})
    return {"rows": rows, "repeats": bench.repeats}


def task_ynn(task: Mapping[str, Any]) -> Dict[str, Any]:
    """The network under XLA's default options vs the project's step options, interleaved.

    At the batches a step of ``ours`` runs the network at (B images, B·N_aug views): forward and
    fwd+bwd, each compiled from one lowering twice (``compiler_options`` {} and the project's
    step options: on CPU, YNNPACK fusions off) and timed alternately.
    """
    bench = network_bench(task)
    params = bench.variables["params"]
    knobs = lib.knobs(bench.preset.adapt)
    batches = task.get("batches", sorted({knobs.batch_size, knobs.batch_size * knobs.num_views}))
    options = lib.step_compiler_options()
    nets = network_functions(bench.model, bench.variables)
    rows = []
    for nb in batches:
        images = bench.images(nb)
        for kind in ("fwd", "fwdbwd"):
            lowered = nets[kind].lower(params, images)
            compiled = {"xla_default": lowered.compile(), "project": compile_lowered(lowered, options)}
            counts = {name: c.as_text().count("__ynn_fusion") for name, c in compiled.items()}
            row = interleaved_ab(compiled, (params, images), bench.repeats)
            rows.append({"batch": nb, "kind": kind, "ynn_fusions": counts, **row})
    return {"rows": rows, "repeats": bench.repeats, "options": options}


def task_remat(task: Mapping[str, Any]) -> Dict[str, Any]:
    """XLA temporaries and time of two network passes' gradient (ours' shape) under remat policies.

    The loss sums the product of two predictions, the second on images scaled by a stop-gradient
    of the first (as ours' views depend on D̂), so both passes' activations meet at the loss. Each
    pass is wrapped in ``jax.checkpoint`` with the policy (``none``: no checkpoint; ``task["policies"]``,
    default all three); compiled with the preset's step options (or the task's
    ``compiler_options``), timed alternately.
    """
    bench = network_bench(task)
    height, width = bench.model.config.resolution
    stats = bench.variables["batch_stats"]
    nb = int(task.get("batch", lib.knobs(bench.preset.adapt).batch_size))
    options = step_options(task.get("compiler_options", bench.preset.step_compiler_options))
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(2, nb, height, width, 3)).astype(np.float32))

    def apply(params, x):
        return bench.model.apply({"params": params, "batch_stats": stats}, x, train=False)

    policies = {"none": None, "dots_saveable": jax.checkpoint_policies.dots_saveable,
                "nothing_saveable": jax.checkpoint_policies.nothing_saveable}
    policies = {name: policies[name] for name in task.get("policies", policies)}
    compiled, temp = {}, {}
    for name, policy in policies.items():
        fn = apply if policy is None else jax.checkpoint(apply, policy=policy)

        def loss(params, fn=fn):
            first = fn(params, images[0])
            second = fn(params, images[1] * jax.lax.stop_gradient(jnp.mean(first)))
            return jnp.sum(first * second)

        compiled[name], _ = compile_jitted(jax.jit(jax.grad(loss)), bench.variables["params"], options=options)
        temp[name] = xla_memory(compiled[name]).get("temp_mb")
    row = interleaved_ab(compiled, (bench.variables["params"],), bench.repeats)
    return {"batch": nb, "repeats": bench.repeats, "options": options, "temp_mb": temp,
            "time_s": {name: row[f"{name}_s"] for name in policies}, "rel_diff": row["rel_diff"]}


WORKERS = {"torch": worker_torch}
TASKS = {"network": task_network, "torch": task_torch, "maxpool": task_maxpool, "ynn": task_ynn,
         "remat": task_remat}

# ------------------------------------------------------------------------------ the xla section's plan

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


def plan_xla(preset, methods, base):
    # Flags need a process each, so variants cannot be interleaved within one: rotate
    # through them XLA_ROUNDS times instead and keep each one's best round.
    return [({**base, "kind": "network", "variant": v, "round": r}, {"XLA_FLAGS": flags})
            for r in range(XLA_ROUNDS) for v, flags in XLA_VARIANTS]


def xla_diffs(results: List[Dict[str, Any]], dump_dir: Path, preset: BenchPreset) -> None:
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


# ------------------------------------------------------------------------------ tables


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
    ok = _best_rounds(succeeded(results))
    base = {row["batch"]: row for r in ok if r["variant"] == "baseline" and not r["xla_flags"] for row in r["rows"]}
    rows = []
    for r in ok:
        diff = r.get("max_abs_diff")
        diff = diff if isinstance(diff, str) else (f"{diff:.1e}" if diff is not None else "—")
        emitted = ", ".join(f"{k} ×{v}" for k, v in sorted(r["emitted"].items()))
        for row in r["rows"]:
            ref = base.get(row["batch"])
            rows.append([r["variant"], f"`{r['xla_flags']}`" if r["xla_flags"] else "(none)", row["batch"],
                         fmt_s(row["fwd_s"]), fmt_s(row["fwdbwd_s"]),
                         speedup(ref["fwdbwd_s"], row["fwdbwd_s"]) if ref else "—", diff, emitted])
    rounds = max((r["rounds"] for r in ok), default=0)
    text = (f"The UNet alone (eval-mode BatchNorm, gradient w.r.t. the parameters) under XLA CPU flags and "
            f"variants, one process per variant, {rounds} rotations through all variants, the faster one kept; "
            "speed-up of fwd+bwd against the baseline row, output difference of the forward against "
            "the baseline (same input). `emitted`: what the compiled program contains (library fusions, custom "
            "calls, plain XLA convolutions) — a flag that changes nothing there changes nothing.\n\n"
            + table(["variant", "XLA_FLAGS", "batch", "fwd", "fwd+bwd", "speed-up", "max |Δ out|", "emitted"], rows))
    return text + errors(results)


def render_torch(results, preset) -> str:
    ok = succeeded(results)
    if ok and "skipped" in ok[0]:
        return f"Skipped: {ok[0]['skipped']}."

    def one(r):
        rows = [[row["batch"], row["layout"], fmt_s(row["fwd_s"]), fmt_s(row["fwdbwd_s"])] for row in r["rows"]]
        return (f"PyTorch {r['torch_version']} ({r['threads']} threads), the same UNet "
                f"(`experiments.bench.torch_unet`, weights shared through `pcal_jax.convert`: max |Δ| of the "
                f"outputs vs Flax {r['max_abs_diff_vs_flax']:.1e} on outputs up to {r['output_scale']:.2f} m), "
                f"eval-mode BatchNorm, gradient of the summed output.\n\n"
                + table(["batch", "layout", "fwd", "fwd+bwd"], rows))
    return render_each(results, one)


def render_maxpool(results, preset) -> str:
    def one(r):
        rows = [[row["batch"], fmt_s(row["reduce_window_s"]), fmt_s(row["slices_s"]),
                 speedup(row["reduce_window_s"], row["slices_s"]), f"{row['grad_rel_diff']:.1e}"] for row in r["rows"]]
        return (f"The UNet's fwd+bwd (gradient w.r.t. the parameters, eval-mode BatchNorm) with the 3×3 stride-1 "
                f"max of its anti-aliased pools as XLA's reduce-window (`flax.linen.max_pool`, whose gradient "
                f"is a select-and-scatter) and as `model.max_pool_3x3` (maxima of shifted slices, the gradient to "
                f"each window's first maximum); both compiled in one process and timed alternately, medians of "
                f"{r['repeats']} calls each. Gradient difference: max |Δ| over the parameters / max |gradient|.\n\n"
                + table(["batch", "reduce-window", "shifted slices", "speed-up", "gradient difference"], rows))
    return render_each(results, one)


def render_ynn(results, preset) -> str:
    def one(r):
        rows = [[row["kind"], row["batch"], fmt_s(row["xla_default_s"]), fmt_s(row["project_s"]),
                 speedup(row["xla_default_s"], row["project_s"]), f"{row['rel_diff']:.1e}",
                 f"{row['ynn_fusions']['xla_default']} / {row['ynn_fusions']['project']}"] for row in r["rows"]]
        return (f"The UNet (eval-mode BatchNorm; fwd+bwd: gradient w.r.t. the parameters) at the batch sizes a "
                f"step of `ours` runs it at, one lowering compiled twice: with XLA's default options and with "
                f"the project's step options {options_text(r['options'], '(none: not on CPU)')} "
                f"(`adapt.step_compiler_options()`, what `make_adapter` and pretraining use); timed "
                f"alternately, medians of {r['repeats']} calls each. Difference: max |Δ| of the outputs / max |output|.\n\n"
                + table(["evaluation", "batch", "XLA defaults", "project options", "speed-up", "difference",
                         "YNN fusions (default / project)"], rows))
    return render_each(results, one)


def render_remat(results, preset) -> str:
    def one(r):
        base_t, base_m = r["time_s"]["none"], r["temp_mb"]["none"]
        rows = [[name, fmt_mb(r["temp_mb"][name]), fmt_s(r["time_s"][name]),
                 f"{r['time_s'][name] / base_t:.2f}×", f"{r['temp_mb'][name] / base_m:.2f}×"]
                for name in r["time_s"]]
        return (f"Gradient w.r.t. the parameters of `sum(f(x₁) · f(x₂ · stop_gradient(mean f(x₁))))` — two "
                f"passes of the UNet at batch {r['batch']} whose activations meet at the loss, as the step of "
                f"`ours` has them — with each pass under `jax.checkpoint(policy=...)`; compiled with "
                f"{options_text(r['options'], 'XLA defaults')}; medians of {r['repeats']} calls, timed "
                f"alternately; largest gradient difference {r['rel_diff']:.1e} relative.\n\n"
                + table(["policy", "XLA temp", "time", "time vs none", "temp vs none"], rows))
    return render_each(results, one)


STUDIES = {
    "xla": Section("XLA CPU flags and variants (the network alone)", plan_xla, render_xla, after=xla_diffs),
    "torch": Section("PyTorch reference UNet (oneDNN)", one_task("torch"), render_torch),
    "maxpool": Section("max-pool as shifted slices vs reduce-window (the network alone)", one_task("maxpool"),
                       render_maxpool),
    "ynn": Section("YNNPACK fusions on/off: XLA's default options vs the project's step options (the network alone)",
                   one_task("ynn"), render_ynn),
    "remat": Section("rematerialisation of the network's two passes: XLA temporaries and time", one_task("remat"),
                     render_remat),
}
