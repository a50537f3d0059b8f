"""``python -m experiments.bench``: how fast calibration runs, and why (writes BENCHMARKS.md).

Examples::

    python -m experiments.bench                                   # default preset, default sections
    python -m experiments.bench --preset paper                    # 256×512, full-width UNet (slow)
    python -m experiments.bench --sections step --methods ours,flip
    python -m experiments.bench --sections compile,subsample,adapt,xla,torch,vs_torch,maxpool,ynn,remat  # opt-in
    python -m experiments.bench --preset paper --sections vs_torch --repeats 3
    python -m experiments.bench --preset paper --sections step \\
        --xla-flags=--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED

Every measurement runs in a fresh child process (``--child`` or ``--worker``, internal; ``runner``): peak RSS
is then the measurement's own, XLA flags and the host device count can differ per
measurement, and nothing compiled by one measurement is reused by another (compile times are
real: the persistent compilation cache is never enabled here). The parent prints each table
and replaces its own blocks inside ``<!-- bench:begin -->`` … ``<!-- bench:end -->`` of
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
* ``compile`` — per method: the step compiled with the project's options, with LLVM at XLA's
  -O3 instead of -O2, and without XLA's fusion emitters: compile seconds and step time of each.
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
* ``vs_torch`` — ``ours``' step (both branches) and XLA's fwd+bwd at its batch beside PyTorch's
  fwd+bwd, in two workers that stay alive and are timed in turn, round after round (each ratio
  within a round: issue 19's "step ≤ 1.1 × 2 × oneDNN's fwd+bwd" measured under one drift).
* ``maxpool`` — the network's fwd+bwd with ``model.max_pool_3x3`` vs XLA's reduce-window max,
  interleaved in one process (what the shifted-slice pool saves).
* ``ynn`` — the network's fwd and fwd+bwd at the step's batch sizes compiled with XLA's default
  options vs the project's step options (CPU: YNNPACK fusions off), interleaved.
* ``remat`` — the gradient of two network passes (ours' shape) with each pass under
  ``jax.checkpoint`` policies: XLA's temporary memory and time (what rematerialisation would save).

Required network work (what each method cannot avoid computing; B images, N_aug views):
``presets.required_work``, e.g. ours = one forward+backward on the B images, one on the B·N
views and the frozen reference's forwards on 2 stretched copies per image.
"""

from __future__ import annotations

import argparse
import datetime
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional, Sequence

from experiments import REPO_ROOT, use_repo_native_cache
from experiments.bench import knn, lib, network, step
from experiments.bench.presets import DEFAULT_SECTIONS, SECTIONS, BenchPreset, bench_presets
from experiments.bench.render import block_order, load_note, machine_line, update_benchmarks_text
from experiments.bench.runner import child_main, run_section, worker_main
from pcal_jax import io

TASKS = {**step.TASKS, **knn.TASKS, **network.TASKS}
WORKERS = {**step.WORKERS, **network.WORKERS}
STUDIES = {**step.STUDIES, **knn.STUDIES, **network.STUDIES}


def render_block(section: str, preset: BenchPreset, results, command: str) -> str:
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    study = STUDIES[section]
    return (f"### {preset.name} preset: {study.title}\n\n"
            f"`{command}` — {stamp}; {machine_line()}; {load_note(results)}.\n\n{study.render(results, preset)}\n")


def _names(text: Optional[str], default: Sequence[str], *, every: Sequence[str] = ()) -> tuple:
    """Comma-separated names; ``default`` when not given; ``every`` for ``all``."""
    if not text:
        return tuple(default)
    if every and text.strip() == "all":
        return tuple(every)
    return tuple(name.strip() for name in text.split(",") if name.strip())


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="default", help="default | paper | smoke (default: default)")
    parser.add_argument("--methods", help="comma-separated method ids for the step section (default: the preset's)")
    parser.add_argument("--sections", help=f"comma-separated: {', '.join(SECTIONS)}, or all "
                                           f"(default: {','.join(DEFAULT_SECTIONS)})")
    parser.add_argument("--repeats", type=int, help="timed calls per measurement (default: the preset's)")
    parser.add_argument("--out", default=str(REPO_ROOT / "BENCHMARKS.md"), help="markdown file to update")
    parser.add_argument("--no-write", action="store_true", help="print the tables, write nothing")
    parser.add_argument("--json", help="also write every raw result to this JSON file")
    parser.add_argument("--timeout", type=float, help="seconds per child measurement (default: the preset's)")
    parser.add_argument("--xla-flags", default="", help="extra XLA_FLAGS for every measurement, e.g. "
                        "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED")
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--child"]:
        return child_main(argv[1], TASKS)
    if argv[:1] == ["--worker"]:
        return worker_main(argv[1], WORKERS)
    args = _parser().parse_args(argv)
    use_repo_native_cache()  # the children build the native kernels once, as the sweep does

    presets = bench_presets()
    if args.preset not in presets:
        raise SystemExit(f"error: unknown preset {args.preset!r}; valid presets: {', '.join(presets)}")
    preset = presets[args.preset]
    methods = _names(args.methods, preset.methods)
    bad = [m for m in methods if m not in lib.METHODS]
    if bad or not methods:
        raise SystemExit(f"error: unknown methods {', '.join(bad) or '(empty)'}; valid: {', '.join(lib.METHODS)}")
    sections = _names(args.sections, DEFAULT_SECTIONS, every=SECTIONS)
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        raise SystemExit(f"error: unknown sections {', '.join(bad) or '(empty)'}; valid: {', '.join(SECTIONS)}, all")
    if args.repeats is not None and args.repeats < 1:
        raise SystemExit("error: --repeats must be >= 1")

    command = "python -m experiments.bench " + " ".join(shlex.quote(a) for a in argv)
    print(f"{command}\n{machine_line()}", flush=True)
    blocks, raw = {}, {}
    for section in sections:
        print(f"[{section}]", flush=True)
        start = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="bench-") as dump:
            results = run_section(STUDIES[section], preset, methods, repeats=args.repeats, timeout=args.timeout,
                                  dump_dir=dump, xla_flags=args.xla_flags)
        raw[section] = results
        key = f"{preset.name}:{section}"
        blocks[key] = render_block(section, preset, results, command)
        print(blocks[key], flush=True)
        print(f"  ({section}: {time.perf_counter() - start:.0f} s)", flush=True)
        if not args.no_write:  # after every section: a long run killed later keeps what it measured
            path = Path(args.out)
            text = path.read_text() if path.exists() else "# Benchmarks\n"
            io.atomic_write_text(path, update_benchmarks_text(text, {key: blocks[key]}, order=block_order()))
        if args.json:
            io.atomic_write_json(args.json, raw)
    if not args.no_write:
        print(f"wrote {len(blocks)} block(s) to {args.out}")
    return 1 if any("error" in r for rs in raw.values() for r in rs) else 0
