"""One fresh interpreter per measurement: the parent's side and the child's.

A child is ``python -m experiments.bench --child '<task JSON>'``; it runs ``tasks[task["kind"]]``
and prints one line ``BENCH_RESULT <result JSON>`` (with its load and peak RSS added). Peak
RSS is then the measurement's own, XLA flags and the host device count can differ per
measurement, and nothing compiled by one measurement is reused by another.

A *worker* (``--worker '<task JSON>'``) is a child that stays alive: it sets up (compiles,
warms up), prints ``BENCH_READY``, then times one call of the named timer for each line the
parent writes to its stdin (``BENCH_TIME <seconds>``), until ``end``. ``run_interleaved``
starts several workers and times them in turn, round after round, so two programs that
cannot share a process (PyTorch's OpenMP threads and XLA's pool compete when both are alive
in one) are still compared under the same drift of this shared machine's speed.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from experiments import REPO_ROOT
from experiments.bench.presets import BenchPreset
from experiments.bench.timing import peak_rss_mb

RESULT_TAG = "BENCH_RESULT "
READY_TAG = "BENCH_READY "
TIME_TAG = "BENCH_TIME "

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
    interleaved: bool = False  # the plan's tasks are workers, timed in turn (``run_interleaved``)


class Worker(NamedTuple):
    """What a worker task builds: ``timers[name]()`` makes one timed call and returns its seconds;
    ``info`` (JSON-able) goes into the worker's result."""

    timers: Mapping[str, Callable[[], float]]
    info: Dict[str, Any]


def one_task(kind: str) -> Callable[..., Plan]:
    """The plan of a section that runs a single child of ``kind``."""
    return lambda preset, methods, base: [({**base, "kind": kind}, {})]


def child_main(spec: str, tasks: Mapping[str, Callable[[Mapping[str, Any]], Dict[str, Any]]]) -> int:
    task = json.loads(spec)
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    result = tasks[task["kind"]](task)
    result.update({"wall_s": time.perf_counter() - start, "load_before": load_before,
                   "load_after": os.getloadavg()[0]})
    _print_result(result)
    return 0


def worker_main(spec: str, workers: Mapping[str, Callable[[Mapping[str, Any]], Worker]]) -> int:
    """The worker's side of ``run_interleaved`` (stdin: timer names, then ``end``)."""
    task = json.loads(spec)
    worker = workers[task["kind"]](task)
    print(READY_TAG + json.dumps({"timers": list(worker.timers)}), flush=True)
    for line in sys.stdin:
        name = line.strip()
        if name == "end":
            break
        print(TIME_TAG + json.dumps(float(worker.timers[name]())), flush=True)
    _print_result(dict(worker.info))
    return 0


def _print_result(result: Dict[str, Any]) -> None:
    """The child's last line: ``BENCH_RESULT`` and its result, with the process's peak RSS added."""
    result["peak_rss_mb"] = peak_rss_mb()
    print(RESULT_TAG + json.dumps(result, default=_json_default), flush=True)


def _json_default(obj):
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _child_env(env: Optional[Mapping[str, str]]) -> Dict[str, str]:
    full_env = dict(os.environ)
    full_env.update(env or {})
    full_env.setdefault("PYTHONPATH", str(REPO_ROOT))
    return full_env


def _label(task: Mapping[str, Any]) -> str:
    return " ".join(f"{k}={v}" for k, v in task.items() if k not in ("preset",))


def run_child(task: Mapping[str, Any], *, env: Optional[Mapping[str, str]] = None, timeout: float = 1200,
              echo: bool = True) -> Dict[str, Any]:
    """Run one task in a fresh interpreter; its result dict, or ``{"error": ...}``."""
    full_env = _child_env(env)
    cmd = [sys.executable, "-m", "experiments.bench", "--child", json.dumps(task)]
    label = _label(task)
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


class _WorkerProcess:
    """The parent's handle on one worker: its process, its stdout lines (read by a thread, so a
    wait can time out) and its stderr file."""

    def __init__(self, task: Mapping[str, Any], env: Optional[Mapping[str, str]], stderr_dir: Path, index: int):
        self.task = dict(task)
        self.timers: List[str] = []
        self.stderr_path = stderr_dir / f"worker{index}.stderr"
        self._stderr = open(self.stderr_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "experiments.bench", "--worker", json.dumps(task)],
                                     cwd=REPO_ROOT, env=_child_env(env), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self._stderr, text=True, bufsize=1)
        self._lines: "queue.Queue[Optional[str]]" = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)  # end of output: the worker exited

    def read(self, tag: str, deadline: float) -> str:
        """The payload of the next stdout line starting with ``tag`` (other lines are skipped)."""
        while True:
            try:
                line = self._lines.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                raise TimeoutError(f"no {tag.strip()} within the timeout") from None
            if line is None:
                raise RuntimeError(f"worker exited with {self.proc.wait()}: " + self.stderr_tail())
            if line.startswith(tag):
                return line[len(tag):]

    def send(self, text: str) -> None:
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def stderr_tail(self) -> str:
        self._stderr.flush()
        return " | ".join(self.stderr_path.read_text().strip().splitlines()[-12:])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self._stderr.close()


def run_interleaved(plan: Plan, rounds: int, *, timeout: float = 1200, echo: bool = True) -> List[Dict[str, Any]]:
    """Start the plan's workers one at a time (each sets up alone), then ``rounds`` times time
    every worker's every timer once, in turn; a result per worker with ``times``: {timer: [s, ...]}
    (round r is index r in every list), or, when a worker fails (exits, times out), the one-item
    list ``[{"error": ..., "task": that worker's task}]``.

    ``timeout`` bounds each worker's setup and each timed call.
    """
    with tempfile.TemporaryDirectory(prefix="bench-workers-") as tmp:
        workers: List[_WorkerProcess] = []
        current: Optional[_WorkerProcess] = None  # the worker being waited on, named if it fails
        try:
            for index, (task, env) in enumerate(plan):
                if echo:
                    print(f"  [{time.strftime('%H:%M:%S')}] worker {_label(task)}", flush=True)
                current = _WorkerProcess(task, env, Path(tmp), index)
                workers.append(current)
                current.timers = json.loads(current.read(READY_TAG, time.monotonic() + timeout))["timers"]
            times = [{name: [] for name in w.timers} for w in workers]
            loads = [os.getloadavg()[0]]
            for r in range(rounds):
                if echo:
                    print(f"  [{time.strftime('%H:%M:%S')}] round {r + 1}/{rounds}", flush=True)
                for current, wtimes in zip(workers, times):
                    for name in current.timers:
                        current.send(name)
                        wtimes[name].append(json.loads(current.read(TIME_TAG, time.monotonic() + timeout)))
                loads.append(os.getloadavg()[0])
            results = []
            for current, wtimes in zip(workers, times):
                current.send("end")
                result = json.loads(current.read(RESULT_TAG, time.monotonic() + timeout))
                results.append({**result, "task": current.task, "times": wtimes,
                                "load_before": min(loads), "load_after": max(loads)})
            return results
        except (TimeoutError, RuntimeError, OSError) as exc:
            return [{"error": f"interleaved worker: {exc}", "task": current.task if current else {}}]
        finally:
            for w in workers:
                w.close()


def run_section(section: Section, preset: BenchPreset, methods: Sequence[str], *, repeats: Optional[int] = None,
                timeout: Optional[float] = None, dump_dir: Optional[str] = None,
                xla_flags: str = "") -> List[Dict[str, Any]]:
    """Every child of ``section``, one after the other; ``xla_flags`` are added to each one's."""
    base: Task = {"preset": preset.name}
    if repeats:
        base["repeats"] = repeats
    if section.interleaved:
        plan = [(task, _with_flags(env, xla_flags)) for task, env in section.plan(preset, methods, base)]
        return run_interleaved(plan, repeats or preset.repeats, timeout=timeout or preset.timeout_s)
    results = []
    for index, (task, env) in enumerate(section.plan(preset, methods, base)):
        env = _with_flags(env, xla_flags)
        if section.after and dump_dir:
            task = {**task, "dump": str(Path(dump_dir) / f"variant{index}")}
        result = run_child(task, env=env, timeout=timeout or preset.timeout_s)
        if "axis" in task and "error" not in result:
            result["axis"] = task["axis"]
        results.append(result)
    if section.after and dump_dir:
        section.after(results, Path(dump_dir), preset)
    return results


def _with_flags(env: Mapping[str, str], xla_flags: str) -> Optional[Dict[str, str]]:
    """``env`` with ``xla_flags`` appended to its (or this process's) XLA_FLAGS; None if empty."""
    env = dict(env)
    if xla_flags:
        env["XLA_FLAGS"] = " ".join(f for f in (env.get("XLA_FLAGS", os.environ.get("XLA_FLAGS", "")), xla_flags) if f)
    return env or None
