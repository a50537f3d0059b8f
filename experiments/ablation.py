"""``python -m experiments.ablation``: the paper's loss ablation (Table B.2) on the embedded benchmark.

Offline adaptation with 10 % of one room's images (at least one) and N_aug = 10, evaluated on
the rest of the room, for each of our three losses alone — normal, stretch, Chamfer (ours with
the other two weights at 0) — all three together, and the baselines' losses (flip, mask,
photometric, pseudo labelling), beside no adaptation. Two rooms, as in the paper (OmniScenes
Room 5 under dataset shift and the Wedding Hall, a large scene): the dataset-shift room is a
room of the target split, the large room one of the large split.

Which room: the *typical* one of its kind, by a rule fixed before any method runs — among the
split's rooms of the paper's kind (both of the paper's rooms are OmniScenes rooms: a room of
the OmniScenes-like target for Room 5, its wedding hall for the Wedding Hall), the one whose
source-network MAE is the median (the lower median for an even count); a split without a
room of that kind (e.g. a real data set) uses all its rooms. ``--validation`` draws the rooms
from the held-out validation scenes instead.

Writes ``<out>/ablation.md`` (ours beside the paper's B.2, labelled) and ``ablation.json``, both
atomically; ``main`` returns the MAE table.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import jax
import numpy as np

from experiments import REPO_ROOT, enable_compilation_cache
from experiments.configs import PRESETS, get_config
from experiments.sweep import Runner, source_state
from pcal_jax.data.splits import split_plan
from pcal_jax import adapt, io, metrics
from pcal_jax.methods import get_method
from pcal_jax.protocols import PROTOCOLS, run_protocol

__all__ = ["LOSSES", "typical_room", "ablate_room", "main"]

PAPER_CSV = Path(__file__).resolve().parent / "paper" / "other_tables.csv"
PAPER_LABEL = "paper (real data, OmniScenes)"
PROTOCOL = "offline_10pct"
# The rows of Table B.2: (row label, method id, the method's hyper-parameter overrides).
LOSSES: Tuple[Tuple[str, str, dict], ...] = (
    ("No Adaptation", "no_adaptation", {}),
    ("Flip", "flip", {}),
    ("Mask", "mask", {}),
    ("Photometric", "photometric", {}),
    ("Pseudo Labelling", "pseudo_label", {}),
    ("Normal", "ours", {"stretch_weight": 0.0, "chamfer_weight": 0.0}),
    ("Stretch", "ours", {"chamfer_weight": 0.0, "normal_weight": 0.0}),
    ("Chamfer", "ours", {"stretch_weight": 0.0, "normal_weight": 0.0}),
    ("Ours (all three)", "ours", {}),
)
# Our split -> the paper's room (task column of other_tables.csv) and its kind in our benchmark:
# (target domain, layout) of the rooms it is chosen among.
ROOMS = (("target", "Room 5 (dataset shift)", "loss_ablation_room5_offline10pct", ("omniscenes", "room")),
         ("large", "Wedding Hall (large scene)", "loss_ablation_weddinghall_offline10pct", ("omniscenes", "banquet")))


def rooms_of_kind(runner: Runner, split_name: str, kind: Tuple[str, str]) -> List[int]:
    """Scene ids of ``split_name``'s rooms of ``kind`` = (domain, layout), from the split's plan."""
    plan = split_plan(runner.target_data_config(), split_name)
    return [i for i, room in enumerate(plan) if (room.domain, room.layout) == tuple(kind)]


def typical_room(runner: Runner, split, candidates: Optional[Sequence[int]] = None) -> Tuple[int, Dict[int, float]]:
    """Among ``candidates`` (scene ids; default all of ``split``'s rooms), the room with the median
    source-network MAE, and every candidate's MAE."""
    source = source_state(runner)
    pred = np.concatenate([np.asarray(runner.predict(source, split.images[i:i + 8]))
                           for i in range(0, len(split.images), 8)])
    per_image = np.asarray(metrics.batch_depth_metrics(pred, split.depths)["MAE"])
    ids = np.unique(split.scene_ids) if not candidates else np.asarray(candidates)
    rooms = {int(r): float(per_image[split.scene_ids == r].mean()) for r in ids}
    order = sorted(rooms, key=lambda r: (rooms[r], r))
    return order[(len(order) - 1) // 2], rooms


def ablate_room(runner: Runner, split, room: int, *, seed: int = 0) -> Dict[str, float]:
    """MAE on ``room``'s held-out images after offline adaptation with each row of ``LOSSES``."""
    index = np.flatnonzero(split.scene_ids == room)
    images, depths, scenes = split.images[index], split.depths[index], split.scene_ids[index]
    config = runner.protocol_adapt_config(PROTOCOL)  # the sweep's offline_10pct cells' N_aug
    source = runner.splits["source_train"]
    out = {}
    for label, name, params in LOSSES:
        method = get_method(name, params)
        adapter = adapt.make_adapter(method, runner.model, config)
        result = run_protocol(adapter.step, runner.predict, adapter.init(runner.variables), images, scenes,
                              PROTOCOLS[PROTOCOL], config, requires=method.requires, depths=depths,
                              source_images=source.images, source_depths=source.depths, seed=seed)
        scores = metrics.aggregate(metrics.batch_depth_metrics(result.predictions, depths[result.eval_indices]))
        out[label] = scores["MAE"]
    return out


def paper_table() -> Dict[str, Dict[str, float]]:
    """Table B.2's MAE: task -> row label -> value."""
    table: Dict[str, Dict[str, float]] = {}
    with open(PAPER_CSV, newline="") as f:
        for row in csv.DictReader(f):
            if row["table"] == "B.2" and row["metric"] == "MAE":
                table.setdefault(row["task"], {})[row["method"]] = float(row["value"])
    return table


def markdown(ours: Dict[str, Dict[str, float]], rooms: Dict[str, int], preset: str) -> str:
    paper = paper_table()
    header = ["loss"] + [f"ours: {split} room {rooms[split]}" for split, _, _, _ in ROOMS] + \
             [f"{PAPER_LABEL}: {name}" for _, name, _, _ in ROOMS]
    lines = [f"# Loss ablation (Table B.2), preset `{preset}`", "",
             "MAE after offline adaptation on 10 % of one room's images (N_aug = 10), evaluated on the rest. "
             "Bold: best per column. The paper's columns are its own numbers on real data, for trends only.", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    columns = [ours[split] for split, _, _, _ in ROOMS] + [paper.get(task, {}) for _, _, task, _ in ROOMS]
    best = [min(c.values()) if c else None for c in columns]
    for label, _, _ in LOSSES:
        cells = []
        for column, top in zip(columns, best):
            value = column.get(label)
            cells.append("–" if value is None else (f"**{value:.4f}**" if value == top else f"{value:.4f}"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> Dict[str, Dict[str, float]]:
    parser = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default", help=" | ".join(PRESETS))
    parser.add_argument("--out", help="output folder (default: results/ablation-<preset>)")
    parser.add_argument("--validation", action="store_true", help="rooms of the held-out validation scenes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.preset not in PRESETS:
        raise SystemExit(f"error: unknown preset {args.preset!r}; valid presets: {', '.join(PRESETS)}")
    config = get_config(args.preset)
    out = Path(args.out) if args.out else REPO_ROOT / "results" / f"ablation-{args.preset}"
    enable_compilation_cache()
    runner = Runner(config, Path(tempfile.gettempdir()), progress=not args.no_progress, validation=args.validation)
    table: Dict[str, Dict[str, float]] = {}
    rooms: Dict[str, int] = {}
    for split_name, paper_name, _, kind in ROOMS:
        split = runner.splits[split_name]
        candidates = rooms_of_kind(runner, split_name, kind)
        rooms[split_name], source_mae = typical_room(runner, split, candidates)
        which = f"{kind[0]} {kind[1]} rooms" if candidates else "rooms"
        print(f"{split_name}: room {rooms[split_name]} (source MAE {source_mae[rooms[split_name]]:.3f}, the median "
              f"of {len(source_mae)} {which}) plays {paper_name}", flush=True)
        table[split_name] = ablate_room(runner, split, rooms[split_name], seed=args.seed)
    text = markdown(table, rooms, config.preset)
    io.atomic_write_text(out / "ablation.md", text)
    io.atomic_write_json(out / "ablation.json", {"preset": config.preset, "rooms": rooms, "mae": table,
                                                 "validation": args.validation, "seed": args.seed,
                                                 "num_views": runner.protocol_adapt_config(PROTOCOL).views.num_views,
                                                 "jax_version": jax.__version__})
    print(text)
    print(f"wrote {out / 'ablation.md'}")
    return table


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
