"""Where a compiled step's time goes: an XLA profile attributed to source files.

The optimised HLO's stack-frame tables name the Python file and function that emitted each
instruction (``hlo_sources``); a ``jax.profiler`` trace gives each thunk's exclusive time
(``trace_exclusive_us``); ``categorize`` sorts the stacks into the parts of a step, and a fusion
goes to the part most of its fused instructions come from (``thunk_category``).
"""

from __future__ import annotations

import gzip
import json
import re
import shutil
import tempfile
from collections import Counter, defaultdict
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import jax

from experiments.bench.timing import block

_INSTRUCTION = re.compile(r"(?:ROOT )?%([\w.\-]+) = ")


def _computation_name(line: str) -> Optional[str]:
    """The name a stripped HLO line opens a computation with (``%name (params) -> type {``), else None."""
    header = re.match(r"(?:ENTRY )?%([\w.\-]+) \(.*\{$", line)
    return header[1] if header and " = " not in line.split("(", 1)[0] else None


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
        header = _computation_name(line)
        if header is not None:
            comp = header
            continue
        m = _INSTRUCTION.match(line)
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


UNATTRIBUTED = "unattributed (no source info)"


def hlo_fused_instructions(hlo_text: str) -> Dict[str, List[str]]:
    """Each instruction that calls computations (a fusion, a wrapped op) -> the names of the
    instructions inside them, nested calls included."""
    body: Dict[str, List[str]] = defaultdict(list)
    calls: Dict[str, List[str]] = {}
    comp = None
    for raw in hlo_text.splitlines():
        line = raw.strip()
        header = _computation_name(line)
        if header is not None:
            comp = header
            continue
        m = _INSTRUCTION.match(line)
        if m and comp is not None:
            body[comp].append(m[1])
            found = re.findall(r"calls=%([\w.\-]+)", line)
            if found:
                calls[m[1]] = found

    def inside(name: str, seen: frozenset) -> List[str]:
        out = []
        for c in calls.get(name, []):
            if c in seen:
                continue
            for instr in body.get(c, []):
                out.append(instr)
                out.extend(inside(instr, seen | {c}))
        return out

    return {name: inside(name, frozenset()) for name in calls}


def thunk_category(name: str, sources: Mapping[str, Sequence[Tuple[str, str]]],
                   fused: Mapping[str, Sequence[str]]) -> str:
    """The part of the step a thunk's time belongs to.

    A fusion takes the category most of its attributed fused instructions have (ties to the
    root's): its root alone can mislead — a network layer's parameter-gradient reduction whose
    root is the ``add_any`` summing two uses of the parameters carries the frame of the step
    that made both uses.
    """
    own = categorize(sources.get(name, [("op_name:", "")]))
    votes = Counter(categorize(sources[i]) for i in fused.get(name, ()) if i in sources)
    votes.pop(UNATTRIBUTED, None)
    if not votes:
        return own
    if votes.get(own) == max(votes.values()):
        return own
    return max(votes, key=votes.get)


def categorize(stack: Sequence[Tuple[str, str]]) -> str:
    """The part of the step an instruction belongs to, from its source stack."""
    files = [f for f, _ in stack]
    funcs = [fn for _, fn in stack]
    if any(f.endswith("model.py") or "/flax/" in f or (f.startswith("op_name:") and "UNet" in f) for f in files):
        return "network (fwd + bwd)"
    # The native grid search's custom call, or the XLA searches (known by their function names,
    # whichever module holds them).
    if any("pcal_jax/native/" in f for f in files) or "_select_neighbours" in " ".join(funcs):
        return "kNN search"
    if any(f.endswith("pointcloud.py") for f in files):
        return "point subsampling" if "subsample" in funcs else "normals, Chamfer, gathers"
    if (any(f.endswith("warp.py") or f.endswith("pcal_jax/stretch.py") or f.endswith("views.py") for f in files)
            or "make_views" in funcs or "_one_view" in funcs):
        return "synthetic views (splat, stretch)"
    if any("/optax/" in f for f in files):
        return "optimizer update"
    if any("pcal_jax/losses/" in f or "pcal_jax/methods/" in f for f in files):
        return "losses (other)"
    if any(f.endswith("sphere.py") for f in files):
        return "geometry (sphere)"
    if any(f.endswith("adapt.py") for f in files):
        return "step bookkeeping (finite checks, select)"
    return UNATTRIBUTED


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
    text = compiled.as_text()
    sources, containers, fused = hlo_sources(text), hlo_containers(text), hlo_fused_instructions(text)
    tmp = tempfile.mkdtemp(prefix="bench-trace-")
    try:
        with jax.profiler.trace(tmp):
            for _ in range(reps):
                block(compiled(*args))
        exclusive = trace_exclusive_us(tmp, reps)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    parts: Counter = Counter()
    for name, us in exclusive.items():
        if name in sources and name not in containers:
            parts[thunk_category(name, sources, fused)] += us / 1e3
    return dict(parts)
