"""``python -m experiments.localization``: map-free localization with calibrated depth (Table B.3).

For each reference room (a procedural scene of ``--style``, default the target domain), one
reference panorama and queries at known poses (random yaw) within δ = 1, 2, 3 m of it — the
bands (0.25, 1], (1, 2], (2, 3] m of 3-D distance. Each method adapts the source network on
the reference image alone (N_aug = 20, ``pcal_jax.protocols``' online protocol on a one-image
scene), its predicted depth is upsampled to the features' resolution, and every query is
localized against the map of (reference image, depth) (``pcal_jax.tasks.localization``). The
``gt_depth`` row uses the rendered ground-truth depth instead (the pipeline's own ceiling).
The paper's "SSL" row is ``pseudo_label`` here (its self-supervised pseudo-labelling, Eq. 7).

One JSON line per finished (method, room) in ``<out>/units.jsonl``; a rerun resumes, ``--fresh``
starts over, a folder made with another config is refused. Writes ``tables.md`` (ours beside
the paper's real-data rows, labelled) and ``queries.png``.

Examples::

    python -m experiments.localization --preset smoke --out results/localization-smoke
    python -m experiments.localization                    # default preset, results/localization
    python -m experiments.localization --validation --feature-size 128x256   # choosing the resolution
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import jax
import matplotlib
import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from experiments import REPO_ROOT, enable_compilation_cache
from experiments.configs import get_config
from experiments.pretrain import ensure_source_checkpoint
from experiments.report import read_cells, save_figure
from pcal_jax.checkpoint import load_checkpoint
from pcal_jax import adapt, io, sphere
from pcal_jax.config import override
from pcal_jax.data import DATA_PRESETS, load_splits
from pcal_jax.data.render import render_panorama, sample_camera_positions
from pcal_jax.data.scenes import make_scene
from pcal_jax.methods import get_method
from pcal_jax.model import make_model
from pcal_jax.protocols import PROTOCOLS, run_protocol
from pcal_jax.tasks.localization import LocalizationConfig, build_map, localize, pose_errors, resize_panorama
from pcal_jax.tasks.localization.pipeline import downsample_depth

__all__ = ["LocalizationPreset", "PRESETS", "PAPER_ROWS", "plan_queries", "run", "summarize", "markdown", "main"]

PAPER_CSV = Path(__file__).resolve().parent / "paper" / "other_tables.csv"
PAPER_LABEL = "paper (real data, OmniScenes)"
# Our method id -> the paper's row label in Table B.3 (SSL = self-supervised pseudo-labelling).
PAPER_ROWS = {"no_adaptation": "No Adaptation", "flip": "Flip", "mask": "Mask", "crdoco": "CrDoCo",
              "pseudo_label": "SSL", "ours": "Ours"}
PAPER_TASKS = {1: "map_free_localization_1m", 3: "map_free_localization_3m"}
GT_DEPTH = "gt_depth"
VALIDATION_SEED_OFFSET = 1000  # --validation: rooms of other seeds, never the reported ones
METRICS = ("t_err_m", "R_err_deg", "acc_0.1m_5deg", "acc_0.2m_10deg")


@dataclasses.dataclass(frozen=True)
class LocalizationPreset:
    """One localization experiment (every field is part of the results' config hash).

    sweep_preset: the ``experiments.configs`` preset giving the network, its checkpoint, the
      data resolution and the adaptation config every method starts from.
    style, size: the rooms (``pcal_jax.data.scenes.make_scene``); scene_seeds: one reference each.
    distances: δ of the query bands; queries_per_distance: queries per band per room.
    feature_height/width: resolution of reference and queries for local features (the
      predicted depth is upsampled to it; the network sees the reference rendered at its own
      resolution as the benchmark renders its images).
    num_views: N_aug; adapt_epochs: passes over the one reference image (one step each).
    """

    name: str
    sweep_preset: str
    methods: Tuple[str, ...]
    scene_seeds: Tuple[int, ...]
    style: str = "target"
    size: str = "medium"
    distances: Tuple[int, ...] = (1, 2, 3)
    queries_per_distance: int = 10
    feature_height: int = 256
    feature_width: int = 512
    num_views: int = 20
    adapt_epochs: int = 1
    seed: int = 0
    grid_extent: float = 3.0
    grid_size: int = 10
    num_yaws: int = 8
    map_height: int = 64
    map_width: int = 128
    top_k: int = 5

    def replace(self, **changes) -> "LocalizationPreset":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


ALL_METHODS = (GT_DEPTH, "no_adaptation", "flip", "mask", "crdoco", "pseudo_label", "ours")
PRESETS: Dict[str, LocalizationPreset] = {
    # Seconds: the test's end-to-end run (a 32x64 network, one room, one band, a small map).
    "smoke": LocalizationPreset(name="smoke", sweep_preset="smoke", methods=(GT_DEPTH, "no_adaptation", "ours"),
                                scene_seeds=(0,), distances=(1,), queries_per_distance=2, feature_height=64,
                                feature_width=128, num_views=2, grid_extent=1.0, grid_size=3, num_yaws=2,
                                map_height=32, map_width=64, top_k=2),
    "default": LocalizationPreset(name="default", sweep_preset="default", methods=ALL_METHODS,
                                  scene_seeds=tuple(range(4))),
}


# --------------------------------------------------------------------------- data


def plan_queries(scene, seed: int, distances: Sequence[int], per_distance: int, *, pool: int = 600):
    """The reference position (3,) and the queries [(δ, position (3,), yaw)] of one room.

    The reference is the sampled free-space position nearest the room's centre (so the far
    bands exist); the queries of band δ are the first sampled positions at a 3-D distance in
    (δ − 1, δ] (δ = 1: (0.25, 1]) — fewer where the room has no more; yaws uniform in [−π, π).
    """

    positions = sample_camera_positions(scene, pool, seed=seed)
    reference = positions[np.argmin(np.linalg.norm(positions[:, :2], axis=1))]
    distance = np.linalg.norm(positions - reference, axis=1)
    rng = np.random.default_rng(seed)
    queries = []
    for delta in distances:
        low = 0.25 if delta == 1 else delta - 1
        for index in np.flatnonzero((distance > low) & (distance <= delta))[:per_distance]:
            queries.append((int(delta), positions[index], float(rng.uniform(-np.pi, np.pi))))
    return reference, queries


class Room:
    """One reference room's renders, shared by every method."""

    def __init__(self, preset: LocalizationPreset, scene_seed: int, net_size: Tuple[int, int], supersample: int):
        self.seed = scene_seed
        self.scene = make_scene(scene_seed, size=preset.size, style=preset.style)
        self.reference, self.queries = plan_queries(self.scene, scene_seed + 1, preset.distances,
                                                    preset.queries_per_distance)
        size = dict(height=preset.feature_height, width=preset.feature_width)
        self.image, self.depth = render_panorama(self.scene, self.reference, **size)
        factor = preset.feature_height // net_size[0]
        if preset.feature_height != factor * net_size[0] or preset.feature_width != factor * net_size[1]:
            raise SystemExit(f"error: feature size {preset.feature_height}x{preset.feature_width} must be an integer "
                             f"multiple of the network's {net_size[0]}x{net_size[1]}")
        self.factor = factor
        # The network's input: the reference rendered exactly as the benchmark renders its images.
        self.net_image = render_panorama(self.scene, self.reference, height=net_size[0], width=net_size[1],
                                         supersample=supersample)[0]
        self.query_images, self.query_poses = [], []
        for _, position, yaw in self.queries:
            rotation = np.asarray(sphere.rotation_matrix(yaw), np.float64)
            self.query_images.append(render_panorama(self.scene, position, rotation=rotation, **size)[0])
            self.query_poses.append((rotation, position - self.reference))


# --------------------------------------------------------------------------- running


class Experiment:
    """The network, its adaptation steps and the localization config of a preset."""

    def __init__(self, preset: LocalizationPreset, *, progress: bool = True, weights: Optional[Path] = None):
        self.preset = preset
        self.sweep = get_config(preset.sweep_preset)
        data = DATA_PRESETS[self.sweep.data]
        self.net_size, self.supersample = (data.height, data.width), data.supersample
        self.model = make_model(self.sweep.model)
        if weights is not None:  # e.g. a checkpoint of another run; its hash is recorded with the results
            checkpoint = load_checkpoint(weights)
        else:
            checkpoint = ensure_source_checkpoint(self.sweep.pretrain_preset, progress=progress)
        if checkpoint.config != self.model.config:
            raise SystemExit(f"error: pretrain preset {self.sweep.pretrain_preset!r} gives a {checkpoint.config} "
                             f"network, but sweep preset {self.sweep.preset!r} asks for {self.sweep.model!r}")
        self.variables, self.checkpoint_sha = checkpoint.variables, checkpoint.metadata.get("content_sha256")
        self.predict = adapt.make_predict(self.model)
        # The sweep preset's adaptation (the default: one image per step) with this task's N_aug.
        self.adapt_config = override(self.sweep.adapt, {"views.num_views": preset.num_views,
                                                        "epochs": preset.adapt_epochs})
        self._adapters: Dict[str, object] = {}
        self._source = None
        self._load_source = lambda: load_splits(data, progress=progress, splits=("source_train",))["source_train"]
        self.config = LocalizationConfig(
            grid_extent=preset.grid_extent, grid_size=preset.grid_size, num_yaws=preset.num_yaws,
            map_height=preset.map_height, map_width=preset.map_width, top_k=preset.top_k,
            thumb_height=min(16, preset.map_height), thumb_width=min(32, preset.map_width))
        self.device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"

    def depth(self, method_name: str, room: Room) -> Tuple[np.ndarray, float]:
        """(depth at the features' resolution, seconds of adaptation) of ``method_name`` on the room."""

        if method_name == GT_DEPTH:
            return room.depth, 0.0
        start = time.perf_counter()
        method = get_method(method_name)
        if method_name not in self._adapters:
            self._adapters[method_name] = adapt.make_adapter(method, self.model, self.adapt_config)
        adapter = self._adapters[method_name]
        source = {}
        if "source_images" in method.requires:
            self._source = self._source or self._load_source()
            source = dict(source_images=self._source.images, source_depths=self._source.depths)
        result = run_protocol(adapter.step, self.predict, adapter.init(self.variables), room.net_image[None],
                              np.zeros(1, np.int64), PROTOCOLS["online"], self.adapt_config,
                              requires=method.requires, seed=self.preset.seed, **source)
        low = result.predictions[0]
        depth = np.asarray(resize_panorama(low, self.preset.feature_height, self.preset.feature_width))
        return depth, time.perf_counter() - start

    def run_unit(self, method_name: str, room: Room) -> Tuple[dict, list]:
        """One (method, room): its JSON record and the localizations (for the figure)."""

        depth, adapt_s = self.depth(method_name, room)
        low_gt = np.asarray(downsample_depth(room.depth, room.factor))
        low_pred = depth.reshape(low_gt.shape[0], room.factor, low_gt.shape[1], room.factor).mean(axis=(1, 3))
        valid = low_gt > 0
        start = time.perf_counter()
        world = build_map(room.image, depth, self.config)
        world.descriptors.block_until_ready()
        map_s = time.perf_counter() - start
        queries, localizations = [], []
        for (delta, _, _), image, (rotation, translation) in zip(room.queries, room.query_images, room.query_poses):
            start = time.perf_counter()
            found = localize(image, world, self.config, seed=self.preset.seed)
            entry = {"delta": delta, "true_t": translation.tolist(), "success": bool(found.pose.success),
                     "reason": found.pose.reason, "num_matches": found.pose.num_matches,
                     "num_inliers": found.pose.num_inliers, "seconds": round(time.perf_counter() - start, 3),
                     "retrieved_nearest": _retrieved_nearest(world, found.candidates, translation)}
            if found.pose.success:
                t_err, r_err = pose_errors(found.pose.rotation, found.pose.translation, rotation, translation)
                entry.update(est_t=found.pose.translation.tolist(), t_err_m=t_err, R_err_deg=r_err)
            queries.append(entry)
            localizations.append(found)
        record = {"cell": f"{method_name}/room{room.seed}", "method": method_name, "room": room.seed,
                  "depth_mae": float(np.abs(low_pred - low_gt)[valid].mean()), "adapt_s": round(adapt_s, 3),
                  "map_s": round(map_s, 3), "num_map_views": int(len(world.rotations)), "queries": queries}
        return record, localizations


def _retrieved_nearest(world, candidates: np.ndarray, translation: np.ndarray) -> bool:
    """Whether the map translation nearest the query's true position is among the candidates."""
    grid = world.translations[:: world.num_yaws]
    nearest = int(np.argmin(np.linalg.norm(grid[:, :2] - translation[None, :2], axis=1)))
    return bool(nearest in set((np.asarray(candidates) // world.num_yaws).tolist()))


# --------------------------------------------------------------------------- tables


def summarize(records: Sequence[dict]) -> Dict[str, Dict[int, dict]]:
    """method -> δ -> {t_err_m, R_err_deg (medians; a failed query counts as ∞), accuracies, n, failures,
    retrieval (share of queries whose nearest map translation was retrieved)}."""
    out: Dict[str, Dict[int, dict]] = {}
    for record in records:
        for q in record["queries"]:
            out.setdefault(record["method"], {}).setdefault(q["delta"], []).append(q)
    table: Dict[str, Dict[int, dict]] = {}
    for method, bands in out.items():
        for delta, queries in bands.items():
            t = np.array([q.get("t_err_m", math.inf) for q in queries])
            r = np.array([q.get("R_err_deg", math.inf) for q in queries])
            table.setdefault(method, {})[delta] = {
                "t_err_m": float(np.median(t)), "R_err_deg": float(np.median(r)),
                "acc_0.1m_5deg": float(np.mean((t < 0.1) & (r < 5))), "acc_0.2m_10deg": float(np.mean((t < 0.2) & (r < 10))),
                "n": len(queries), "failures": int(sum(not q["success"] for q in queries)),
                "retrieval": float(np.mean([q["retrieved_nearest"] for q in queries])),
            }
    return table


def paper_table() -> Dict[int, Dict[str, List[float]]]:
    """Table B.3: δ -> paper row label -> [t_err_m, R_err_deg, acc(0.1 m, 5°), acc(0.2 m, 10°)]."""
    by_task = {task: delta for delta, task in PAPER_TASKS.items()}
    table: Dict[int, Dict[str, List[float]]] = {}
    with open(PAPER_CSV, newline="") as f:
        for row in csv.DictReader(f):
            if row["table"].startswith("B.3") and row["task"] in by_task:
                table.setdefault(by_task[row["task"]], {})[row["method"]] = [float(v) for v in row["value"].split("|")]
    return table


def _fmt(value: float, digits: int) -> str:
    return "∞" if not math.isfinite(value) else f"{value:.{digits}f}"


def markdown(records: Sequence[dict], preset: LocalizationPreset) -> str:
    table, paper = summarize(records), paper_table()
    methods = [m for m in preset.methods if m in table]
    lines = [f"# Map-free localization (Table B.3), preset `{preset.name}`", "",
             f"Rooms: {len(preset.scene_seeds)} `{preset.style}` ({preset.size}) rooms, one reference each; queries at "
             f"random yaw in distance bands up to δ; features at {preset.feature_height}×{preset.feature_width}; "
             f"map N_t × N_r = {preset.grid_size ** 2} × {preset.num_yaws}; N_aug = {preset.num_views}, "
             f"{preset.adapt_epochs} adaptation step(s) on the reference. Medians count a failed query as ∞. "
             "`gt_depth` maps with the rendered ground-truth depth (the pipeline's ceiling). "
             "SSL (the paper) = `pseudo_label` (ours). The paper's rows are its own numbers on real data "
             "(OmniScenes), beside ours for trends only, never comparable values.", ""]
    if records:
        seconds = [q["seconds"] for r in records for q in r["queries"]]
        # The first map of a process includes its compilation: the median over the units is the warm cost.
        lines += [f"Time ({records[0].get('device', '?')}): median {np.median(seconds):.2f} s per query "
                  f"(retrieval, {preset.top_k} candidate views, SIFT, PnP), {np.median([r['map_s'] for r in records]):.2f} s "
                  f"per map of {records[0]['num_map_views']} views at {preset.map_height}×{preset.map_width}; "
                  f"adaptation median {np.median([r['adapt_s'] for r in records if r['method'] != GT_DEPTH] or [0]):.1f} s.", ""]
    for delta in preset.distances:
        lines += [f"## δ = {delta} m", "",
                  "| method | t_err (m) | R_err (°) | acc (0.1 m, 5°) | acc (0.2 m, 10°) | queries | failures | "
                  "retrieval | depth MAE |", "|" + "---|" * 9]
        for method in methods:
            row = table[method].get(delta)
            if row is None:
                continue
            mae = np.mean([r["depth_mae"] for r in records if r["method"] == method])
            lines.append(f"| {method} | {_fmt(row['t_err_m'], 3)} | {_fmt(row['R_err_deg'], 2)} | "
                         f"{row['acc_0.1m_5deg']:.2f} | {row['acc_0.2m_10deg']:.2f} | {row['n']} | {row['failures']} | "
                         f"{row['retrieval']:.2f} | {mae:.3f} |")
        if delta in paper:
            lines += ["", f"{PAPER_LABEL}, δ = {delta} m:", "", "| method | t_err (m) | R_err (°) | acc (0.1 m, 5°) | "
                      "acc (0.2 m, 10°) |", "|---|---|---|---|---|"]
            for label, values in paper[delta].items():
                lines.append(f"| {label} | " + " | ".join(f"{v:.2f}" for v in values) + " |")
        lines.append("")
    return "\n".join(lines)


def figure(records: Sequence[dict], room: Room, examples: Dict[str, list], path: Path) -> Path:
    """A few queries of the first room: reference, query with its inlier matches, top-down poses."""
    # matplotlib's object API: no pyplot, so no backend is chosen for the user's session.
    fig = Figure(figsize=(13, 7))
    ax = fig.add_subplot(2, 2, 1)
    ax.imshow(room.image)
    ax.set_title(f"reference (room {room.seed})")
    ax.axis("off")
    name = "ours" if "ours" in examples else next(iter(examples))
    found = examples[name][0] if examples[name] else None
    ax = fig.add_subplot(2, 2, 3)
    ax.imshow(room.query_images[0])
    if found is not None and found.pose.inlier_mask is not None:
        keep = found.pose.inlier_mask
        ax.scatter(found.query_xy[keep, 0], found.query_xy[keep, 1], s=4, c="lime")
        ax.scatter(found.query_xy[~keep, 0], found.query_xy[~keep, 1], s=4, c="red")
    ax.set_title(f"query 0 ({name}: inlier matches green, outliers red)")
    ax.axis("off")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(0, 0, "k*", ms=14, label="reference")
    colours = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, record in enumerate(r for r in records if r["room"] == room.seed):
        for q in record["queries"]:
            if "est_t" in q:
                ax.plot([q["true_t"][0], q["est_t"][0]], [q["true_t"][1], q["est_t"][1]], "-", c=colours[i % 10], lw=1)
                ax.plot(q["est_t"][0], q["est_t"][1], "x", c=colours[i % 10])
        ax.plot([], [], "x-", c=colours[i % 10], label=f"{record['method']} (estimate)")
    true = np.array([q["true_t"] for q in records[0]["queries"]]) if records else np.zeros((0, 3))
    ax.plot(true[:, 0], true[:, 1], "ko", mfc="none", label="true query")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, reference frame)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7)
    ax.set_title("top-down: true vs estimated query positions")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, path, dpi=90)


# --------------------------------------------------------------------------- driver


def run(preset: LocalizationPreset, out: Path, *, progress: bool = True, fresh: bool = False,
        weights: Optional[Path] = None) -> List[dict]:
    """Run (or resume) every (method, room) of ``preset`` into ``out``; returns all records."""

    out.mkdir(parents=True, exist_ok=True)
    units_path = out / "units.jsonl"
    config_hash = io.config_hash(preset.to_dict())
    if fresh and units_path.exists():
        units_path.unlink()
    done = read_cells(units_path)
    stale = [c for c, r in done.items() if r.get("config_hash") != config_hash]
    if stale:
        raise SystemExit(f"error: {units_path} holds units of another config ({stale[0]}, ...); "
                         "use another --out or --fresh")
    todo = {seed: [m for m in preset.methods if f"{m}/room{seed}" not in done] for seed in preset.scene_seeds}
    todo = {seed: methods for seed, methods in todo.items() if methods}
    examples: Dict[str, list] = {}
    first_room: Optional[Room] = None
    if todo:  # nothing left: only the tables are rewritten, no network loaded
        experiment = Experiment(preset, progress=progress, weights=weights)
        other = [c for c, r in done.items() if r.get("checkpoint_sha256") != experiment.checkpoint_sha]
        if other:
            raise SystemExit(f"error: {units_path} holds units of another source network ({other[0]}, ...); "
                             "use another --out or --fresh")
        bar = tqdm(total=sum(map(len, todo.values())), desc="units", unit="unit", disable=not progress,
                   dynamic_ncols=True)
        for seed, methods in todo.items():
            room = Room(preset, seed, experiment.net_size, experiment.supersample)
            first_room = first_room or room
            for method in methods:
                record, found = experiment.run_unit(method, room)
                record.update(config_hash=config_hash, config=preset.to_dict(), device=experiment.device,
                              checkpoint_sha256=experiment.checkpoint_sha)
                io.append_line(units_path, json.dumps(record, sort_keys=True))
                done[record["cell"]] = record
                if room is first_room:
                    examples[method] = found
                bar.update(1)
        bar.close()
    records = [done[f"{m}/room{s}"] for s in preset.scene_seeds for m in preset.methods if f"{m}/room{s}" in done]
    io.atomic_write_text(out / "tables.md", markdown(records, preset))
    if first_room is not None:
        figure([r for r in records if r["room"] == first_room.seed], first_room, examples, out / "queries.png")
    return records


def _parse_size(text: str) -> Tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"error: --feature-size must be HxW (e.g. 256x512), got {text!r}")
    return h, w


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.localization", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default", help=" | ".join(PRESETS))
    parser.add_argument("--out", help="output folder (default: results/localization-<preset>)")
    parser.add_argument("--methods", help=f"comma-separated subset of {','.join(ALL_METHODS)}")
    parser.add_argument("--style", help="scene style of the rooms (a pcal_jax.data.scenes style name)")
    parser.add_argument("--rooms", type=int, help="number of reference rooms")
    parser.add_argument("--feature-size", help="HxW of the images for local features")
    parser.add_argument("--adapt-epochs", type=int, help="adaptation steps on the reference")
    parser.add_argument("--weights", type=Path, help="a source checkpoint file to use instead of the preset's")
    parser.add_argument("--validation", action="store_true", help="rooms of held-out seeds (for choosing settings)")
    parser.add_argument("--fresh", action="store_true", help="discard finished units in --out")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.preset not in PRESETS:
        raise SystemExit(f"error: unknown preset {args.preset!r}; valid presets: {', '.join(PRESETS)}")
    preset = PRESETS[args.preset]
    changes: dict = {}
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        bad = [m for m in methods if m not in ALL_METHODS]
        if bad or len(set(methods)) != len(methods):
            raise SystemExit(f"error: --methods must name distinct methods of {', '.join(ALL_METHODS)}, got {args.methods!r}")
        changes["methods"] = methods
    if args.style:
        changes["style"] = args.style
    rooms = args.rooms if args.rooms is not None else len(preset.scene_seeds)
    if rooms < 1:
        raise SystemExit(f"error: --rooms must be positive, got {rooms}")
    offset = VALIDATION_SEED_OFFSET if args.validation else 0
    changes["scene_seeds"] = tuple(range(offset, offset + rooms))
    if args.feature_size:
        changes["feature_height"], changes["feature_width"] = _parse_size(args.feature_size)
    if args.adapt_epochs is not None:
        if args.adapt_epochs < 1:
            raise SystemExit(f"error: --adapt-epochs must be positive, got {args.adapt_epochs}")
        changes["adapt_epochs"] = args.adapt_epochs
    preset = preset.replace(**changes)
    out = Path(args.out) if args.out else REPO_ROOT / "results" / (f"localization-{preset.name}"
                                                                  + ("-validation" if args.validation else ""))
    enable_compilation_cache()
    start = time.perf_counter()
    records = run(preset, out, progress=not args.no_progress, fresh=args.fresh, weights=args.weights)
    print(markdown(records, preset))
    print(f"wrote {out / 'tables.md'} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
