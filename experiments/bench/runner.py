"""One fresh interpreter per measurement: the parent's side and the child's.

A child is ``python -m experiments.bench --child '<task JSON>'``; it runs ``tasks[task["kind"]]``
and prints one line ``BENCH_RESULT <result JSON>`` (with its load and peak RSS added). Peak
RSS is then the measurement's own, XLA flags and the host device count can differ per
measurement, and nothing compiled by one measurement is reused by another.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from experiments import REPO_ROOT
from experiments.bench.presets import BenchPreset
from experiments.bench.timing import peak_rss_mb

RESULT_TAG = "BENCH_RESULT "

Task = Dict[str, Any]
Plan = List[Tuple[Task, Dict[str, str]]]  # [(task, extra environment), ...]


class Section(NamedTuple):
    """A ``--sections`` entry: its block title, the children it runs, the markdown of their results.

    plan(preset, methods, base) -> [(task, env), ...], each task extending ``base``.
    render(results, preset) -> markdown.
    after(results, dump_dir, preset): optional; each task then gets a ``dump`` path prefix in
      ``dump_dir`` to write arrays to, and ``after`` adds what compares them to the results.
    """

    title: str
    plan: Callable[..., Plan]
    render: Callable[..., str]
    after: Optional[Callable[[List[Dict[str, Any]], Path, BenchPreset], None]] = None


def one_task(kind: str) -> Callable[..., Plan]:
    """The plan of a section that runs a single child of ``kind``."""
    return lambda preset, methods, base: [({**base, "kind": kind}, {})]


def child_main(spec: str, tasks: Mapping[str, Callable[[Mapping[str, Any]], Dict[str, Any]]]) -> int:
    task = json.loads(spec)
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    result = tasks[task["kind"]](task)
    result.update({"wall_s": time.perf_counter() - start, "load_before": load_before,
                   "load_after": os.getloadavg()[0], "peak_rss_mb": peak_rss_mb()})
    print(RESULT_TAG + json.dumps(result, default=_json_default), flush=True)
    return 0


def _json_default(obj):
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def run_child(task: Mapping[str, Any], *, env: Optional[Mapping[str, str]] = None, timeout: float = 1200,
              echo: bool = True) -> Dict[str, Any]:
    """Run one task in a fresh interpreter; its result dict, or ``{"error": ...}``."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    full_env.setdefault("PYTHONPATH", str(REPO_ROOT))
    cmd = [sys.executable, "-m", "experiments.bench", "--child", json.dumps(task)]
    label = " ".join(f"{k}={v}" for k, v in task.items() if k not in ("preset",))
    if echo:
        flags = f"XLA_FLAGS={env['XLA_FLAGS']}" if env and env.get("XLA_FLAGS") else ""
        print(f"  [{time.strftime('%H:%M:%S')}] {label} {flags}", flush=True)
    try:
        proc = subprocess.run(cmd, cwd=REPO_ROOT, env=full_env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s", "task": dict(task)}
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG):])
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-12:]
    return {"error": f"child exited with {proc.returncode}: " + " | ".join(tail), "task": dict(task)}


def run_section(section: Section, preset: BenchPreset, methods: Sequence[str], *, repeats: Optional[int] = None,
                timeout: Optional[float] = None, dump_dir: Optional[str] = None,
                xla_flags: str = "") -> List[Dict[str, Any]]:
    """Every child of ``section``, one after the other; ``xla_flags`` are added to each one's."""
    base: Task = {"preset": preset.name}
    if repeats:
        base["repeats"] = repeats
    results = []
    for index, (task, env) in enumerate(section.plan(preset, methods, base)):
        if xla_flags:
            env = dict(env)
            env["XLA_FLAGS"] = " ".join(f for f in (env.get("XLA_FLAGS", os.environ.get("XLA_FLAGS", "")), xla_flags) if f)
        if section.after and dump_dir:
            task = {**task, "dump": str(Path(dump_dir) / f"variant{index}")}
        result = run_child(task, env=env or None, timeout=timeout or preset.timeout_s)
        if "axis" in task and "error" not in result:
            result["axis"] = task["axis"]
        results.append(result)
    if section.after and dump_dir:
        section.after(results, Path(dump_dir), preset)
    return results
