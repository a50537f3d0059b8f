"""Markdown for BENCHMARKS.md: number formats, tables, notes, and the generated blocks.

The generated region lies between ``BEGIN`` and ``END``; inside it each block is
``<!-- bench:block KEY -->`` … ``<!-- bench:endblock -->`` with KEY ``<preset>:<section>``.
"""

from __future__ import annotations

import json
import math
import platform
import re
from collections import Counter
from typing import Any, Callable, List, Mapping, Optional, Sequence

import jax

from experiments.bench.presets import SECTIONS

BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"
_BLOCK_RE = re.compile(r"<!-- bench:block (\S+) -->\n(.*?)<!-- bench:endblock -->\n?", re.S)

WORK_LABEL = {"fwdbwd": "fwd+bwd", "fwdbwd_bn": "fwd+bwd of BN affine", "fwd": "fwd", "ref": "ref fwd",
              "fwd_train": "train fwd"}


def fmt_s(x: Optional[float]) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    if x >= 10:
        return f"{x:.1f} s"
    if x >= 1:
        return f"{x:.2f} s"
    return f"{x * 1e3:.0f} ms" if x >= 0.01 else f"{x * 1e3:.1f} ms"


def fmt_mb(x: Optional[float]) -> str:
    if x is None:
        return "—"
    return f"{x / 1024:.2f} GB" if x >= 1024 else f"{x:.0f} MB"


def speedup(slow: float, fast: float) -> str:
    return f"{slow / fast:.2f}×"


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def succeeded(results: Sequence[Mapping[str, Any]]) -> List[Mapping[str, Any]]:
    return [r for r in results if "error" not in r]


def errors(results: Sequence[Mapping[str, Any]]) -> str:
    errs = [r for r in results if "error" in r]
    return "".join(f"\n\n**failed**: `{json.dumps(r.get('task'))}`: {r['error']}" for r in errs)


def render_each(results, one: Callable[[Mapping[str, Any]], str]) -> str:
    """``one(result)`` for every result that ran, then the errors of those that did not."""
    return "".join(one(r) for r in succeeded(results)) + errors(results)


def load_note(results: Sequence[Mapping[str, Any]]) -> str:
    loads = [r[k] for r in results for k in ("load_before", "load_after") if k in r]
    return f"load average (1 min) {min(loads):.1f}–{max(loads):.1f}" if loads else "load average —"


def options_text(options: Mapping[str, Any], empty: str) -> str:
    return ", ".join(f"`{k}={v}`" for k, v in options.items()) or empty


def work_text(work: Sequence[str]) -> str:
    """``["fwdbwd@2", "fwdbwd@2", "ref@4"]`` as ``2×fwd+bwd(2) + ref fwd(4)``."""
    parts = []
    for item, count in Counter(work).items():
        kind, nb = item.split("@")
        parts.append(("2×" if count == 2 else "") + f"{WORK_LABEL[kind]}({nb})")
    return " + ".join(parts) if parts else "none"


def machine_line() -> str:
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

