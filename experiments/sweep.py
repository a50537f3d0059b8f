"""``python -m experiments.sweep``: the paper's comparison on the embedded benchmark.

Runs every cell (method × shift × protocol × seed) of a preset, one JSON line per finished
cell in ``<out>/cells.jsonl`` (with ``--shard K/N``, one file a shard: ``cells.shard-K-of-N.jsonl``),
then writes ``tables.md`` (ours beside the paper's numbers, labelled as the paper's) and figures. Rerunning the same command skips finished cells; a
sweep killed at any moment resumes without losing or duplicating a cell (a torn last line is
dropped and the cell rerun); ``--fresh`` starts over.

Examples::

    python -m experiments.sweep                       # default preset, results/default
    python -m experiments.sweep --preset smoke --out results/smoke
    python -m experiments.sweep --methods ours,no_adaptation --shifts gamma --dry-run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import List, NamedTuple, Optional, Sequence

import jax
import numpy as np
from tqdm import tqdm

import pcal_jax
from experiments import REPO_ROOT, enable_compilation_cache, report
from experiments.configs import COLUMNS, OFFLINE_SHIFT, PRESETS, VARIANTS, SweepConfig, get_config
from experiments.report import read_results
from experiments.pretrain import ensure_source_checkpoint
from pcal_jax import adapt, io, metrics
from pcal_jax.checkpoint import load_checkpoint
from pcal_jax.config import AdaptConfig, override
from pcal_jax.data import DATA_PRESETS, load_splits
from pcal_jax.data.splits import split_identity
from pcal_jax.data.real import CACHE_VERSION, load_real_dataset
from pcal_jax.methods import METHODS, get_method
from pcal_jax.model import make_model
from pcal_jax.protocols import PROTOCOLS, run_protocol
from pcal_jax.shifts import SHIFTS, apply_shift

VALIDATION_SEED_OFFSET = 1000  # --validation draws target scenes from data seed + this
DATA_SEED_STRIDE = 100  # data seed d draws target scenes from data seed + d · this (d < 10: below validation's)
TARGET_SPLITS = ("target", "large", "small")


class Cell(NamedTuple):
    """One unit of work and of resumption: a method under a protocol and a shift, with an
    adaptation seed and a data seed (which target rooms; 0 = the benchmark's own)."""

    protocol: str
    shift: str
    method: str
    seed: int
    data_seed: int = 0

    @property
    def id(self) -> str:
        data = f"/data{self.data_seed}" if self.data_seed else ""
        return f"{self.protocol}/{self.shift}/{self.method}{data}/seed{self.seed}"


# --------------------------------------------------------------------------------------
# Planning and validation.
# --------------------------------------------------------------------------------------


def _parse_list(text: Optional[str], valid: Sequence[str], what: str) -> Optional[tuple]:
    if text is None:
        return None
    items = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in items if s not in valid]
    if bad or not items:
        raise SystemExit(f"error: unknown {what} {', '.join(bad) or '(empty)'}; valid {what}: {', '.join(valid)}")
    return items


def _parse_ints(text: str, flag: str) -> tuple:
    try:
        return tuple(int(s) for s in text.split(","))
    except ValueError:
        raise SystemExit(f"error: {flag} takes comma-separated integers, got {text!r}") from None


def plan_cells(config: SweepConfig) -> List[Cell]:
    """All cells of a config, in run order (cheap methods first within each shift)."""
    cells = []
    for data_seed in config.data_seeds:
        for seed in config.seeds:
            for protocol in config.protocols:
                shifts = (OFFLINE_SHIFT,) if protocol.startswith("offline") else config.shifts
                for shift in shifts:
                    for method in config.methods:
                        cells.append(Cell(protocol, shift, method, seed, data_seed))
    return cells


def resolve_config(args: argparse.Namespace) -> SweepConfig:
    """The preset with the command line's selections and ``--set`` overrides applied (validated)."""
    config = get_config(args.preset)
    changes = {}
    for field, text, valid in (
        ("methods", args.methods, list(COLUMNS)),
        ("shifts", args.shifts, list(SHIFTS)),
        ("protocols", args.protocols, list(PROTOCOLS)),
    ):
        parsed = _parse_list(text, valid, field)
        if parsed is not None:
            changes[field] = parsed
    if args.seeds is not None:
        changes["seeds"] = _parse_ints(args.seeds, "--seeds")
    if getattr(args, "data_seeds", None) is not None:
        changes["data_seeds"] = _parse_ints(args.data_seeds, "--data-seeds")
        if not all(0 <= d < VALIDATION_SEED_OFFSET // DATA_SEED_STRIDE for d in changes["data_seeds"]):
            raise SystemExit(f"error: --data-seeds must lie in 0..{VALIDATION_SEED_OFFSET // DATA_SEED_STRIDE - 1}")
    try:  # SweepConfig checks the rest (repeated names, negative seeds)
        config = config.replace(**changes)
    except (TypeError, ValueError) as error:
        raise SystemExit(f"error: {error}") from None
    return apply_overrides(config, getattr(args, "set", None) or ())


def code_version() -> str:
    """git commit of the repo (``+dirty`` with local changes), or the package version."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
        if commit.returncode == 0:
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                                   capture_output=True, text=True, timeout=10).stdout.strip()
            return commit.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return f"pcal_jax-{pcal_jax.__version__}"


# --------------------------------------------------------------------------------------
# Running.
# --------------------------------------------------------------------------------------


class Runner:
    """Holds what cells share: data, shifted splits, the source network, compiled steps."""

    def __init__(self, config: SweepConfig, out: Path, *, progress: bool = True, validation: bool = False,
                 dataset: str = "embedded", data_root: Optional[Path] = None, data_split: Optional[str] = None,
                 weights: Optional[Path] = None):
        self.config, self.out, self.progress = config, out, progress
        self.data_config = DATA_PRESETS[config.data]
        if dataset == "embedded":
            self.splits = load_splits(self.data_config, progress=progress)
            # The target splits' identity (config and DATA_VERSION): a folder from another
            # benchmark version is refused even where the config reads the same.
            data_provenance = {"dataset": "embedded",
                               "data_config_hash": io.config_hash(split_identity(self.data_config, "target"))}
        else:
            # Real target data at the preset's resolution; the UDA baselines' source pairs come
            # from the embedded source domain (no Matterport3D here), at the same size.
            self.splits = load_real_dataset(dataset, data_root, height=self.data_config.height,
                                            width=self.data_config.width, split=data_split, progress=progress)
            self.splits.update(load_splits(self.data_config, progress=progress, splits=("source_train",)))
            data_provenance = {"dataset": dataset, "data_root": str(data_root), "data_split": data_split,
                               "data_config_hash": io.config_hash({"dataset": dataset, "split": data_split,
                                                                   "height": self.data_config.height,
                                                                   "width": self.data_config.width,
                                                                   "version": CACHE_VERSION})}
        if dataset != "embedded" and config.data_seeds != (0,):
            raise SystemExit("error: --data-seeds draws other rooms of the embedded benchmark; a real data set has its own")
        # Held-out target scenes for choosing hyper-parameters: same generator, another seed,
        # so no reported cell is ever used for tuning. The source splits stay the same.
        self._target_seed = self.data_config.seed + (VALIDATION_SEED_OFFSET if validation else 0)
        if validation:
            held_out = dataclasses.replace(self.data_config, seed=self._target_seed)
            self.splits.update(load_splits(held_out, progress=progress, splits=TARGET_SPLITS))
        self._data_splits = {0: self.splits}
        self.model = make_model(config.model)
        if weights is not None:
            checkpoint = load_checkpoint(weights)  # e.g. Pano3D weights from `python -m pcal_jax.convert`
        else:
            checkpoint = ensure_source_checkpoint(config.pretrain_preset, progress=progress)
        if checkpoint.config != self.model.config:
            raise SystemExit(
                f"error: pretrain preset {config.pretrain_preset!r} gives a {checkpoint.config} network, "
                f"but sweep preset {config.preset!r} asks for model preset {config.model!r}"
            )
        self.variables, self.checkpoint_meta = checkpoint.variables, checkpoint.metadata
        self.predict = adapt.make_predict(self.model)
        self._steps, self._shifted = {}, {}
        self.config_hash = io.config_hash(config.to_dict())
        self.provenance = {
            "config": config.to_dict(),
            "config_hash": self.config_hash,
            **data_provenance,
            "checkpoint_sha256": self.checkpoint_meta.get("content_sha256"),
            "code_version": code_version(),
            "jax_version": jax.__version__,
            "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}",
            "host": platform.node(),
        }

    def target_data_config(self, data_seed: int = 0):
        """The DataConfig whose target splits this runner adapts on for ``data_seed``
        (the validation scenes' seed with ``validation``)."""
        return dataclasses.replace(self.data_config, seed=self._target_seed + DATA_SEED_STRIDE * data_seed)

    def splits_for(self, data_seed: int) -> dict:
        """The splits with data seed ``data_seed``'s target rooms (the source splits are shared)."""
        if data_seed not in self._data_splits:
            self._data_splits[data_seed] = {**self.splits, **load_splits(self.target_data_config(data_seed),
                                                                         progress=self.progress, splits=TARGET_SPLITS)}
        return self._data_splits[data_seed]

    def shifted(self, shift: str, seed: int, data_seed: int = 0):
        key = (shift, seed, data_seed)
        if key not in self._shifted:
            self._shifted[key] = apply_shift(shift, self.splits_for(data_seed), seed=seed)
        return self._shifted[key]

    def method(self, name: str):
        """The registry entry ``name`` (a variant's base method) with the config's ``method_params``."""
        name = VARIANTS[name].base if name in VARIANTS else name
        prefix = name + "."
        return get_method(name, {k[len(prefix):]: v for k, v in self.config.method_params if k.startswith(prefix)})

    def protocol_adapt_config(self, protocol_name: str, method_name: Optional[str] = None):
        """``cell_adapt_config`` of this runner's sweep config (every cell and the ablation use this)."""
        return cell_adapt_config(self.config, protocol_name, method_name)

    def adapter(self, method_name: str, protocol_name: str):
        """``(Adapter, AdaptConfig)`` of a method under a protocol's N_aug (compiled once, reused)."""
        adapt_config = self.protocol_adapt_config(protocol_name, method_name)
        key = (method_name, adapt_config)
        if key not in self._steps:
            self._steps[key] = (adapt.make_adapter(self.method(method_name), self.model, adapt_config), adapt_config)
        return self._steps[key]

    def run_cell(self, cell: Cell) -> dict:
        start = time.perf_counter()
        method = self.method(cell.method)
        split = self.shifted(cell.shift, cell.seed, cell.data_seed)
        adapter, adapt_config = self.adapter(cell.method, cell.protocol)
        source = self.splits["source_train"]
        result = run_protocol(
            adapter.step, self.predict, adapter.init(self.variables), split.images, split.scene_ids,
            PROTOCOLS[cell.protocol], adapt_config,
            requires=method.requires, depths=split.depths, source_images=source.images,
            source_depths=source.depths, seed=cell.seed,
        )
        gts = split.depths[result.eval_indices]
        has_gt = (gts > 0).any(axis=(1, 2))
        per_image = metrics.batch_depth_metrics(result.predictions[has_gt], gts[has_gt])
        scores = metrics.aggregate(per_image)
        # Per room (the unit a method adapts on): what the report's paired bootstrap resamples.
        rooms, image_mae = split.scene_ids[result.eval_indices][has_gt], np.asarray(per_image["MAE"])
        datasets = split.dataset_ids[result.eval_indices][has_gt]
        # Rooms of another data seed are other rooms: their keys say which.
        prefix = f"data{cell.data_seed}:" if cell.data_seed else ""
        # Each room's images are the weights that make the rooms' MAEs the cell's pooled one
        # (report.agreement_intervals).
        scene_mae, scene_images = {}, {}
        for room in np.unique(rooms):
            here = rooms == room
            scene_mae[f"{prefix}{room}"], scene_images[f"{prefix}{room}"] = float(image_mae[here].mean()), int(here.sum())
        # Each target data set on its own (the paper's per-data-set tables); the cell's own
        # metrics pool every image, as the paper's aggregated tables do.
        per_dataset = {}
        if len(split.dataset_names) > 1:
            for d, name in enumerate(split.dataset_names):
                keep = datasets == d
                if keep.any():
                    subset = metrics.aggregate({k: np.asarray(v)[keep] for k, v in per_image.items()})
                    per_dataset[name] = {**{m: subset[m] for m in metrics.METRIC_NAMES},
                                         "num_images": subset["num_images"],
                                         "rooms": [f"{prefix}{room}" for room in np.unique(rooms[keep])]}
        losses = [log["loss"] for log in result.logs if np.isfinite(log.get("loss", np.nan))]
        record = {
            "cell": cell.id, "protocol": cell.protocol, "shift": cell.shift, "method": cell.method, "seed": cell.seed,
            "data_seed": cell.data_seed,
            **{name: scores[name] for name in metrics.METRIC_NAMES},
            "num_images": scores["num_images"],
            "num_scenes": int(len(np.unique(split.scene_ids))),
            "scene_mae": scene_mae,
            "scene_images": scene_images,
            "per_dataset": per_dataset,
            "steps": len(result.logs),
            "skipped_updates": int(result.state.skipped),
            "mean_loss": float(np.mean(losses)) if losses else None,
            "wall_s": round(time.perf_counter() - start, 3),
            **self.provenance,
        }
        if cell.method in self.config.qualitative_methods:
            first = 0
            io.save_arrays(
                self.out / "qualitative" / (cell.id.replace("/", "_") + ".npz"),
                {
                    "image": split.images[result.eval_indices[first]],
                    "gt": gts[first],
                    "pred": result.predictions[first],
                },
                metadata={"cell": cell.id},
            )
        return record


def source_state(runner) -> adapt.AdaptState:
    """The source network as an adaptation state (no adaptation), for ``runner.predict``.

    Needs only ``runner.model`` and ``runner.variables``.
    """
    return adapt.make_adapter(get_method("no_adaptation"), runner.model, AdaptConfig()).init(runner.variables)


def cell_adapt_config(config: SweepConfig, protocol_name: str, method_name: Optional[str] = None):
    """The ``AdaptConfig`` a cell runs with: the sweep's, with the protocol's N_aug or the preset's
    ``protocol_num_views`` where that names the protocol, then the changes of ``method_name`` if
    that is a variant (``experiments.configs.VARIANTS``)."""
    adapt_config = PROTOCOLS[protocol_name].adapt_config(config.adapt)
    overrides = dict(config.protocol_num_views)
    if protocol_name in overrides:
        adapt_config = override(adapt_config, {"views.num_views": overrides[protocol_name]})
    if method_name in VARIANTS:
        adapt_config = VARIANTS[method_name].adapt_config(adapt_config)
    return adapt_config


def estimate_seconds(cells: Sequence[Cell], config: SweepConfig) -> float:
    """Rough wall-time estimate for ``--dry-run``, from per-step costs measured at 64×128.

    Scaled by pixels relative to 64×128 and by batch × (1 + N_aug) for view-based methods;
    compile time counted once per method and N_aug. Good to a factor of ~2.
    """
    data = DATA_PRESETS[config.data]
    scale = data.height * data.width / (64 * 128)
    per_image_step = {"no_adaptation": 0.0, "bn_stats": 0.02, "gt_training": 0.03, "flip": 0.06, "mask": 0.06,
                      "pseudo_label": 0.15, "t2net": 0.08, "crdoco": 0.12, "feature_consistency": 0.12}
    total, compiled = 0.0, set()
    images = getattr(data, "approx_target_images", 30)
    for cell in cells:
        protocol = PROTOCOLS[cell.protocol]
        cell_views = cell_adapt_config(config, cell.protocol, cell.method).views
        n_views = cell_views.num_views
        adapt_images = images if protocol.train_fraction is None else max(1, math.ceil(images * protocol.train_fraction))
        cost = per_image_step.get(cell.method, 0.04 * (1 + n_views * (2 if cell_views.per_loss else 1)))
        total += adapt_images * cost * scale + 0.5
        if (cell.method, n_views) not in compiled:
            compiled.add((cell.method, n_views))
            total += 20.0 * (1 if cell.method in per_image_step else 2)
    return total


def build_parser() -> argparse.ArgumentParser:
    """The sweep's command line."""
    parser = argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="default", help="smoke | default | paper | report (default: default)")
    parser.add_argument("--methods", help="comma-separated method ids (default: the preset's)")
    parser.add_argument("--shifts", help="comma-separated online shifts (default: the preset's)")
    parser.add_argument("--protocols", help="comma-separated: online, offline_5pct, offline_10pct, continual")
    parser.add_argument("--seeds", help="comma-separated adaptation seeds (default: the preset's)")
    parser.add_argument("--data-seeds", help="comma-separated data seeds 0..9: other target rooms (default: the preset's)")
    parser.add_argument("--out", help="output folder (default: results/<preset>)")
    parser.add_argument("--fresh", action="store_true",
                        help="discard finished cells in --out (with --shard: this shard's) and start over")
    parser.add_argument("--shard", metavar="K/N",
                        help="run shard K of N (0 <= K < N): every N-th cell; shards share --out, each "
                             "appending to its own cells.shard-K-of-N.jsonl (e.g. --shard $SLURM_ARRAY_TASK_ID/8)")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and an estimate, run nothing")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--validation", action="store_true",
                        help="run on held-out target scenes (another data seed) for choosing hyper-parameters")
    parser.add_argument("--dataset", default="embedded", choices=("embedded", "stanford", "omniscenes"),
                        help="target data: the embedded benchmark (default) or a real data set under --data-root")
    parser.add_argument("--data-root", type=Path, help="folder holding stanford/ or omniscenes/ (real data sets)")
    parser.add_argument("--split", dest="data_split",
                        help="OmniScenes capture split (default turtlebot) or one Stanford area (default: all)")
    parser.add_argument("--weights", type=Path,
                        help="source network checkpoint (.msgpack, e.g. from python -m pcal_jax.convert) "
                             "instead of the shipped/pretrained one")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a config field by its dotted name: an AdaptConfig field "
                             "(--set learning_rate=3e-4, --set views.num_views=4, --set geometry.scale_invariant=false) "
                             "or a method's hyper-parameter (--set mask.drop_fraction=0.2); repeatable")
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)

    if args.preset not in PRESETS:
        raise SystemExit(f"error: unknown preset {args.preset!r}; valid presets: {', '.join(PRESETS)}")
    config = resolve_config(args)
    if args.dataset != "embedded" and args.data_root is None:
        raise SystemExit(f"error: --dataset {args.dataset} needs --data-root (the folder holding {args.dataset}/)")
    if args.dataset != "embedded" and args.validation:
        raise SystemExit("error: --validation draws held-out scenes of the embedded benchmark; it has no real-data form")
    if args.weights is not None and not args.weights.exists():
        raise SystemExit(f"error: --weights {args.weights}: no such file")
    suffix = ("-validation" if args.validation else "") + ("" if args.dataset == "embedded" else f"-{args.dataset}")
    out = Path(args.out) if args.out else REPO_ROOT / "results" / (config.preset + suffix)
    cells = plan_cells(config)
    shard = parse_shard(args.shard)
    mine = cells if shard is None else shard_cells(cells, *shard)

    if args.dry_run:
        which = "" if shard is None else f" (shard {shard[0]}/{shard[1]}: {len(mine)} of them)"
        print(f"preset {config.preset}: {len(cells)} cells{which} -> {out}")
        for cell in mine:
            print("  " + cell.id)
        print(f"estimated wall time: ~{estimate_seconds(mine, config) / 60:.1f} min (excluding data build and pretraining)")
        return 0

    _check_writable(out)
    enable_compilation_cache()
    cells_path = out / ("cells.jsonl" if shard is None else f"cells.shard-{shard[0]}-of-{shard[1]}.jsonl")
    if args.fresh and cells_path.exists():
        cells_path.unlink()
    done = read_results(out, own=cells_path)
    # The config is checked even when nothing is left to run: a changed --set must not
    # silently re-report old cells.
    config_hash = io.config_hash(config.to_dict())
    changed = [cid for cid, rec in done.items() if cid in {c.id for c in cells} and rec.get("config_hash") != config_hash]
    if changed:
        raise SystemExit(f"error: {len(changed)} finished cells in {cells_path} were made with another config "
                         f"(e.g. {changed[0]}); use another --out or --fresh")
    todo = [c for c in mine if c.id not in done]
    which = "" if shard is None else f" (shard {shard[0]}/{shard[1]}: {len(mine)})"
    print(f"preset {config.preset}: {len(cells)} cells{which}, {len(mine) - len(todo)} already done, "
          f"{len(todo)} to run -> {out}")
    if todo:
        runner = Runner(config, out, progress=not args.no_progress, validation=args.validation,
                        dataset=args.dataset, data_root=args.data_root, data_split=args.data_split,
                        weights=args.weights)
        planned = {c.id for c in cells}
        identity = ("data_config_hash", "checkpoint_sha256")  # the config hash is checked above
        stale = [cid for cid, rec in done.items()
                 if cid in planned and any(rec.get(k) != runner.provenance[k] for k in identity)]
        if stale:
            raise SystemExit(
                f"error: {len(stale)} finished cells in {cells_path} were made with other data or "
                f"another source network "
                f"(e.g. {stale[0]}); use another --out or --fresh"
            )
        bar = tqdm(todo, desc="cells", unit="cell", disable=args.no_progress, dynamic_ncols=True)
        for cell in bar:
            bar.set_postfix_str(cell.id)
            record = runner.run_cell(cell)
            io.append_line(cells_path, json.dumps(record, sort_keys=True))
            done[cell.id] = record
        bar.close()
    records = [done[c.id] for c in cells if c.id in done]
    written = report.write_report(records, out)
    print(report.summary(records))
    for path in written:
        print(f"wrote {path}")
    return 0


def parse_shard(text: Optional[str]) -> Optional[tuple]:
    """``"K/N"`` -> (K, N) with 0 <= K < N (None: the whole sweep)."""
    if text is None:
        return None
    k, sep, n = text.partition("/")
    try:
        k, n = int(k), int(n)
    except ValueError:
        k = n = None
    if not sep or k is None or not 0 <= k < n:
        raise SystemExit(f"error: --shard takes K/N with 0 <= K < N (e.g. 0/4), got {text!r}")
    return k, n


def shard_cells(cells: Sequence[Cell], k: int, n: int) -> List[Cell]:
    """Shard ``k`` of ``n``: every n-th cell of the plan from the k-th (a deterministic 1/n)."""
    return list(cells[k::n])


def _check_writable(out: Path) -> None:
    """Fail before any work when ``out`` cannot hold results."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise SystemExit(f"error: cannot write results to {out}: {error.strerror or error}")


def apply_overrides(config: SweepConfig, assignments: Sequence[str]) -> SweepConfig:
    """``config`` with ``NAME=VALUE`` overrides: a method's hyper-parameter when NAME starts with a
    method id (``mask.drop_fraction``), else an ``AdaptConfig`` field (``views.num_views``).
    Values are parsed and validated against the field's type; errors name the field."""
    adapt_changes, method_changes = {}, dict(config.method_params)
    for item in assignments:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"error: --set takes NAME=VALUE, got {item!r}")
        head = name.partition(".")[0]
        if head in METHODS:
            method_changes[name] = text
        else:
            adapt_changes[name] = text
    parsed = {}
    try:
        adapt_config = override(config.adapt, adapt_changes)
        for name, value in method_changes.items():  # each parsed and validated by its method's own fields
            method, _, field = name.partition(".")
            parsed[name] = getattr(get_method(method, {field: value}).params, field.split(".")[-1])
    except (KeyError, TypeError, ValueError) as error:
        raise SystemExit(f"error: --set: {error.args[0] if error.args else error}")
    return config.replace(adapt=adapt_config, method_params=tuple(sorted(parsed.items())))


if __name__ == "__main__":
    sys.exit(main())
