"""``python -m experiments.localization``: map-free localization with calibrated depth (Table B.3).

The rooms come from the benchmark's target domains (``pcal_jax.data.domains.TARGET_DOMAINS``):
for each domain of the preset and each room seed, a layout of the domain's mix for the split,
as quotas over the preset's rooms (``Domain.allocate_layouts``, as the benchmark's splits: with
2–3 rooms a random draw would let one room type take a domain; ``scenes.make_scene`` in the
domain's style), one reference
panorama and queries at known poses (random yaw) within δ = 1, 2, 3 m of it — the bands
(0.25, 1], (1, 2], (2, 3] m of 3-D distance. Reference and queries stand where the domain's rig
puts a camera (``domains.place_cameras`` as stations: its camera height range, one height per
room for the turtlebot) and their images carry the rig's capture mask (``domains.apply_capture_mask``
on the uint8 image, as the benchmark's splits; the depth is kept). Each method adapts the
source network on the reference image alone (N_aug = 20, ``pcal_jax.protocols``' online
protocol on a one-image scene), its predicted depth is upsampled to the features' resolution,
and every query is localized against the map of (reference image, depth)
(``pcal_jax.tasks.localization``). The ``gt_depth`` row uses the rendered ground-truth depth
(the pipeline's ceiling). The paper's "SSL" row is ``pseudo_label`` here (its self-supervised
pseudo-labelling, Eq. 7). Tables per domain and pooled; each number has a 95 % bootstrap
interval over rooms (queries resampled within the resampled rooms), and ours − no_adaptation
a paired one over rooms (``experiments.stats``).

One JSON line per finished (method, domain, room) in ``<out>/units.jsonl``; a rerun resumes,
``--fresh`` starts over, a folder made with another config is refused. Writes ``tables.md``
(ours beside the paper's real-data rows, labelled) and ``queries.png``.

``--compare-retrieval`` measures, on validation rooms (other seeds), how often each global
descriptor (``retrieval.DESCRIPTORS``) ranks first the map translation nearest the query.

Examples::

    python -m experiments.localization --preset smoke --out results/localization-smoke
    python -m experiments.localization                    # default preset, results/localization-default
    python -m experiments.localization --compare-retrieval --rooms 3   # thumbnail vs network features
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
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import jax
import matplotlib
import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from experiments import REPO_ROOT, enable_compilation_cache
from experiments.configs import get_config
from experiments.pretrain import ensure_source_checkpoint
from experiments.report import read_cells, save_figure
from experiments.stats import Interval, paired_bootstrap
from pcal_jax.checkpoint import load_checkpoint
from pcal_jax import adapt, io, validate
from pcal_jax.config import override
from pcal_jax.data import DATA_PRESETS, load_splits
from pcal_jax.data.domains import TARGET_DOMAINS, TARGET_SPLITS, apply_capture_mask, place_cameras, yaw_rotation
from pcal_jax.data.render import render_panorama
from pcal_jax.data.scenes import make_scene
from pcal_jax.methods import get_method
from pcal_jax.model import make_model
from pcal_jax.protocols import PROTOCOLS, run_protocol
from pcal_jax.tasks.localization import (LocalizationConfig, build_map, localize, pose_errors, resize_panorama,
                                         retrieval, retrieve)
from pcal_jax.tasks.localization.pipeline import downsample_depth

__all__ = ["LocalizationPreset", "PRESETS", "PAPER_ROWS", "plan_queries", "room_layouts", "Room", "bootstrap_interval", "run",
           "summarize", "markdown", "compare_retrieval", "main"]

PAPER_CSV = Path(__file__).resolve().parent / "paper" / "other_tables.csv"
PAPER_LABEL = "paper (real data, OmniScenes)"
# Our method id -> the paper's row label in Table B.3 (SSL = self-supervised pseudo-labelling).
PAPER_ROWS = {"no_adaptation": "No Adaptation", "flip": "Flip", "mask": "Mask", "crdoco": "CrDoCo",
              "pseudo_label": "SSL", "ours": "Ours"}
PAPER_TASKS = {1: "map_free_localization_1m", 3: "map_free_localization_3m"}
GT_DEPTH = "gt_depth"
VALIDATION_SEED_OFFSET = 1000  # --validation: rooms of other seeds, never the reported ones
METRICS = ("t_err_m", "R_err_deg", "acc_0.1m_5deg", "acc_0.2m_10deg")
POOLED = "pooled"


@dataclasses.dataclass(frozen=True)
class LocalizationPreset:
    """One localization experiment (every field is part of the results' config hash).

    sweep_preset: the ``experiments.configs`` preset giving the network, its checkpoint, the
      data resolution and the adaptation config every method starts from.
    domains: target domains (keys of ``domains.TARGET_DOMAINS``); split: whose layout mix the
      rooms draw from (``"target"``, ``"large"``, ``"small"``); scene_seeds: rooms per domain,
      one reference each.
    distances: δ of the query bands; queries_per_distance: queries per band per room.
    feature_height/width: resolution of reference and queries for local features (the
      predicted depth is upsampled to it; the network sees the reference rendered at its own
      resolution as the benchmark renders its images).
    num_views: N_aug; adapt_epochs: passes over the one reference image (one step each).
    retrieval: the global descriptor (``retrieval.DESCRIPTORS``; ``"network"``: the source
      network's bottleneck features, the same network for every method's map).
    """

    name: str
    sweep_preset: str
    methods: Tuple[str, ...]
    scene_seeds: Tuple[int, ...]
    domains: Tuple[str, ...] = tuple(TARGET_DOMAINS)
    split: str = "target"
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
    retrieval: str = "thumbnail"

    def __post_init__(self):
        bad = [d for d in self.domains if d not in TARGET_DOMAINS]
        if not self.domains or bad or len(set(self.domains)) != len(self.domains):
            raise ValueError(f"LocalizationPreset.domains must name distinct domains of {', '.join(TARGET_DOMAINS)}, "
                             f"got {self.domains!r}")
        validate.one_of("LocalizationPreset.split", self.split, tuple(TARGET_SPLITS))
        validate.one_of("LocalizationPreset.retrieval", self.retrieval, tuple(retrieval.DESCRIPTORS))

    def replace(self, **changes) -> "LocalizationPreset":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


ALL_METHODS = (GT_DEPTH, "no_adaptation", "flip", "mask", "crdoco", "pseudo_label", "ours")
PRESETS: Dict[str, LocalizationPreset] = {
    # Seconds: the test's end-to-end run (the 16x32 smoke network, one Stanford-like room, one band,
    # a small map; 128x256 features: at 64x128 the polar caps leave too few SIFT matches).
    "smoke": LocalizationPreset(name="smoke", sweep_preset="smoke", methods=(GT_DEPTH, "no_adaptation", "ours"),
                                scene_seeds=(0,), domains=("stanford",), distances=(1,), queries_per_distance=2,
                                feature_height=128, feature_width=256, num_views=2, grid_extent=1.0, grid_size=3,
                                num_yaws=2, map_height=32, map_width=64, top_k=2),
    # 3 rooms of each target domain (6 references, 180 queries per method).
    "default": LocalizationPreset(name="default", sweep_preset="default", methods=ALL_METHODS,
                                  scene_seeds=tuple(range(3))),
}


# --------------------------------------------------------------------------- data


def plan_queries(positions: np.ndarray, seed: int, distances: Sequence[int], per_distance: int):
    """The reference position (3,) and the queries [(δ, position (3,), yaw)] of one room.

    ``positions``: (P, 3) candidate camera centres (the rig's stations in the room). The
    reference is the one nearest the room's centre in xy (so the far bands exist); the queries
    of band δ are the first positions at a 3-D distance in (δ − 1, δ] (δ = 1: (0.25, 1]) —
    fewer where the room has no more; yaws uniform in [−π, π).
    """

    positions = np.asarray(positions, np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
        raise ValueError(f"plan_queries: positions must be (P, 3) with P >= 1, got shape {positions.shape}")
    centre = positions[:, :2].mean(axis=0)
    reference = positions[np.argmin(np.linalg.norm(positions[:, :2] - centre, axis=1))]
    distance = np.linalg.norm(positions - reference, axis=1)
    rng = np.random.default_rng(seed)
    queries = []
    for delta in distances:
        low = 0.25 if delta == 1 else delta - 1
        for index in np.flatnonzero((distance > low) & (distance <= delta))[:per_distance]:
            queries.append((int(delta), positions[index], float(rng.uniform(-np.pi, np.pi))))
    return reference, queries


def _room_seed(domain: str, scene_seed: int, purpose: int) -> int:
    """A 32-bit seed for (domain, room seed, purpose 0 = layout / 1 = cameras / 2 = yaws / 3 = masks)."""
    code = list(TARGET_DOMAINS).index(domain)
    return int(np.random.SeedSequence([scene_seed, code, purpose, 18]).generate_state(1)[0])


def _captured(rgb: np.ndarray, mask: Optional[str], rng: np.random.Generator) -> np.ndarray:
    """A float render as the rig delivers it: uint8, the rig's hidden pixels painted, back to [0, 1]."""
    q = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    return apply_capture_mask(q, mask, rng).astype(np.float32) / np.float32(255.0)


def room_layouts(preset: LocalizationPreset, domain: str) -> Dict[int, Tuple[str, str]]:
    """``{room seed: (layout, size)}`` of a domain's rooms in ``preset``: the mix of its split as
    quotas over the preset's rooms (``Domain.allocate_layouts``), in room-seed order."""
    layouts = TARGET_DOMAINS[domain].allocate_layouts(preset.split, len(preset.scene_seeds))
    return dict(zip(preset.scene_seeds, layouts))


class Room:
    """One reference room of a target domain and its renders, shared by every method.

    ``domain``: the ``domains.Domain``; ``layout``, ``size``: as given (``of_preset``: the room's
    quota of the preset's rooms), or drawn from the mix for ``split`` when ``layout`` is None;
    ``reference`` (3,) and ``queries`` [(δ, position, yaw)] in the world frame; ``image``,
    ``depth``: the reference at the features' resolution (image masked as the rig's, depth
    whole); ``net_image``: the reference at the network's resolution, rendered as the
    benchmark renders; ``query_images`` and ``query_poses`` [(R, t) relative to the reference].
    """

    POOL = 600  # candidate stations per room

    def __init__(self, domain: str, scene_seed: int, feature_size: Tuple[int, int], net_size: Tuple[int, int],
                 supersample: int, *, split: str = "target", distances: Sequence[int] = (1, 2, 3),
                 per_distance: int = 10, layout: Optional[Tuple[str, str]] = None):
        if domain not in TARGET_DOMAINS:
            raise ValueError(f"Room: unknown domain {domain!r}; valid: {', '.join(TARGET_DOMAINS)}")
        self.domain, self.seed = TARGET_DOMAINS[domain], scene_seed
        rig = self.domain.rig
        if layout is None:
            layout = self.domain.draw_layout(split, np.random.default_rng(_room_seed(domain, scene_seed, 0)))
        self.layout, self.size = layout
        self.scene = make_scene(scene_seed, size=self.size, style=self.domain.style, layout=self.layout)
        # The rig's stations (its heights; one per room for a robot), whatever its path: the
        # queries are captures at known poses, not a trajectory.
        positions, _ = place_cameras(self.scene, dataclasses.replace(rig, path="stations"), self.POOL,
                                     seed=_room_seed(domain, scene_seed, 1))
        self.reference, self.queries = plan_queries(positions, _room_seed(domain, scene_seed, 2), distances,
                                                    per_distance)
        height, width = feature_size
        factor = height // net_size[0]
        if height != factor * net_size[0] or width != factor * net_size[1]:
            raise SystemExit(f"error: feature size {height}x{width} must be an integer multiple of the network's "
                             f"{net_size[0]}x{net_size[1]}")
        self.factor = factor
        masks = np.random.default_rng(_room_seed(domain, scene_seed, 3))
        ref_yaw = 0.0  # the map's frame is the reference camera's
        rgb, self.depth = render_panorama(self.scene, self.reference, height=height, width=width,
                                          rotation=yaw_rotation(ref_yaw))
        self.image = _captured(rgb, rig.mask, masks)
        # The network's input: the reference rendered exactly as the benchmark renders its images.
        net_rgb = render_panorama(self.scene, self.reference, height=net_size[0], width=net_size[1],
                                  rotation=yaw_rotation(ref_yaw), supersample=supersample)[0]
        self.net_image = _captured(net_rgb, rig.mask, masks)
        self.query_images, self.query_poses = [], []
        for _, position, yaw in self.queries:
            rotation = yaw_rotation(yaw)
            rgb = render_panorama(self.scene, position, height=height, width=width, rotation=rotation)[0]
            self.query_images.append(_captured(rgb, rig.mask, masks))
            self.query_poses.append((rotation, position - self.reference))

    @classmethod
    def of_preset(cls, preset: LocalizationPreset, domain: str, scene_seed: int, net_size: Tuple[int, int],
                  supersample: int) -> "Room":
        if scene_seed not in preset.scene_seeds:
            raise ValueError(f"Room.of_preset: room seed {scene_seed} is not one of the preset's {preset.scene_seeds}")
        return cls(domain, scene_seed, (preset.feature_height, preset.feature_width), net_size, supersample,
                   split=preset.split, distances=preset.distances, per_distance=preset.queries_per_distance,
                   layout=room_layouts(preset, domain)[scene_seed])


# --------------------------------------------------------------------------- running


def localization_config(preset: LocalizationPreset, **changes) -> LocalizationConfig:
    """The pipeline's config of a preset (``changes``: LocalizationConfig fields to override)."""
    fields = dict(grid_extent=preset.grid_extent, grid_size=preset.grid_size, num_yaws=preset.num_yaws,
                  map_height=preset.map_height, map_width=preset.map_width, top_k=preset.top_k,
                  thumb_height=min(16, preset.map_height), thumb_width=min(32, preset.map_width),
                  retrieval=preset.retrieval)
    return LocalizationConfig(**{**fields, **changes})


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
        self.config = localization_config(preset)
        # The network descriptor is the source network's, whichever method made the map's depth.
        self.network = retrieval.make_network_descriptor(self.model, self.variables)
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
        world = build_map(room.image, depth, self.config, network=self.network)
        world.descriptors.block_until_ready()
        map_s = time.perf_counter() - start
        queries, localizations = [], []
        for (delta, _, _), image, (rotation, translation) in zip(room.queries, room.query_images, room.query_poses):
            start = time.perf_counter()
            found = localize(image, world, self.config, seed=self.preset.seed)
            entry = {"delta": delta, "true_t": translation.tolist(), "success": bool(found.pose.success),
                     "reason": found.pose.reason, "num_matches": found.pose.num_matches,
                     "num_inliers": found.pose.num_inliers, "seconds": round(time.perf_counter() - start, 3),
                     "retrieved_nearest": _retrieved_nearest(world, found.candidates, translation),
                     "retrieved_top1": _retrieved_nearest(world, found.candidates[:1], translation)}
            if found.pose.success:
                t_err, r_err = pose_errors(found.pose.rotation, found.pose.translation, rotation, translation)
                entry.update(est_t=found.pose.translation.tolist(), t_err_m=t_err, R_err_deg=r_err)
            queries.append(entry)
            localizations.append(found)
        record = {"cell": cell_id(method_name, room.domain.name, room.seed), "method": method_name,
                  "domain": room.domain.name, "room": room.seed, "layout": room.layout,
                  "reference": room.reference.tolist(),
                  "depth_mae": float(np.abs(low_pred - low_gt)[valid].mean()), "adapt_s": round(adapt_s, 3),
                  "map_s": round(map_s, 3), "num_map_views": int(len(world.rotations)), "queries": queries}
        return record, localizations


def cell_id(method: str, domain: str, seed: int) -> str:
    return f"{method}/{domain}/room{seed}"


def _retrieved_nearest(world, candidates: np.ndarray, translation: np.ndarray) -> bool:
    """Whether the map translation nearest the query's true position is among the candidates."""
    grid = world.translations[:: world.num_yaws]
    nearest = int(np.argmin(np.linalg.norm(grid[:, :2] - translation[None, :2], axis=1)))
    return bool(nearest in set((np.asarray(candidates) // world.num_yaws).tolist()))


# --------------------------------------------------------------------------- tables


def _resamples(n: int, groups: Optional[np.ndarray], num_resamples: int, seed: int) -> List[np.ndarray]:
    """Index arrays of bootstrap resamples of n items: items with replacement, or (``groups`` (n,)
    labels) whole groups with replacement, each bringing all of its items (a cluster bootstrap)."""
    rng = np.random.default_rng(seed)
    if groups is None:
        return list(rng.integers(0, n, size=(num_resamples, n)))
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise ValueError(f"bootstrap: groups must be ({n},) labels like the values, got shape {groups.shape}")
    members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
    picks = rng.integers(0, len(members), size=(num_resamples, len(members)))
    return [np.concatenate([members[g] for g in row]) for row in picks]


def _percentile_interval(point: float, samples: Sequence[float], level: float) -> Interval:
    tail = 100 * (1 - level) / 2
    samples = np.asarray(samples, np.float64)
    # No interpolation: a median of a resample can be ∞ (failures), and ∞ − ∞ is not a number.
    low = float(np.percentile(samples, tail, method="lower"))
    high = float(np.percentile(samples, 100 - tail, method="higher"))
    return Interval(float(point), low, high)


def bootstrap_interval(values, statistic: Callable = np.mean, *, groups=None, level: float = 0.95,
                       num_resamples: int = 2000, seed: int = 0) -> Interval:
    """``statistic`` of ``values`` (N,) and its percentile bootstrap interval.

    Args:
      values: (N,) per-query numbers (an accuracy's 0/1, an error with ∞ for a failure).
      statistic: e.g. ``np.mean`` (an accuracy) or ``np.median`` (an error).
      groups: optional (N,) labels (the query's room): resample rooms, each with all its
        queries, instead of queries (rooms are the independent units: a method adapts per room).
      level, num_resamples, seed: the interval's coverage, its resamples, its fixed seed.

    Returns:
      ``stats.Interval(point estimate, low, high)``.
    """
    values = np.asarray(values, np.float64)
    if values.ndim != 1 or len(values) == 0:
        raise ValueError(f"bootstrap_interval needs a non-empty (N,) array, got shape {values.shape}")
    validate.number("bootstrap_interval: level", level, low=0, high=1, low_open=True, high_open=True)
    validate.number("bootstrap_interval: num_resamples", num_resamples, integer=True, positive=True)
    samples = [statistic(values[i]) for i in _resamples(len(values), groups, num_resamples, seed)]
    return _percentile_interval(statistic(values), samples, level)


_STATISTICS = {"t_err_m": np.median, "R_err_deg": np.median, "acc_0.1m_5deg": np.mean, "acc_0.2m_10deg": np.mean}


def _query_columns(queries: Sequence[dict]) -> Dict[str, np.ndarray]:
    t = np.array([q.get("t_err_m", math.inf) for q in queries])
    r = np.array([q.get("R_err_deg", math.inf) for q in queries])
    return {"t_err_m": t, "R_err_deg": r, "acc_0.1m_5deg": ((t < 0.1) & (r < 5)).astype(float),
            "acc_0.2m_10deg": ((t < 0.2) & (r < 10)).astype(float)}


def summarize(records: Sequence[dict], *, level: float = 0.95, num_resamples: int = 1000,
              seed: int = 0) -> Dict[str, Dict[str, Dict[int, dict]]]:
    """scope (each domain, and ``"pooled"``) -> method -> δ -> {each metric of METRICS: an
    ``Interval`` (medians count a failed query as ∞; 95 % cluster bootstrap over rooms), n,
    rooms, failures, retrieval / retrieval_top1 (share of queries whose nearest map translation
    was among the candidates / ranked first), depth_mae (mean over the scope's rooms)}."""
    grouped: Dict[Tuple[str, str, int], list] = {}
    maes: Dict[Tuple[str, str], list] = {}
    for record in records:
        domain = record.get("domain", "?")
        for scope in (domain, POOLED):
            maes.setdefault((scope, record["method"]), []).append(record["depth_mae"])
            for q in record["queries"]:
                grouped.setdefault((scope, record["method"], q["delta"]), []).append((f"{domain}/{record['room']}", q))
    table: Dict[str, Dict[str, Dict[int, dict]]] = {}
    for (scope, method, delta), items in grouped.items():
        rooms = np.array([room for room, _ in items])
        queries = [q for _, q in items]
        columns = _query_columns(queries)
        indices = _resamples(len(queries), rooms, num_resamples, seed)
        row = {name: _percentile_interval(_STATISTICS[name](col), [_STATISTICS[name](col[i]) for i in indices], level)
               for name, col in columns.items()}
        row.update(n=len(queries), rooms=len(set(rooms.tolist())), failures=int(sum(not q["success"] for q in queries)),
                   retrieval=float(np.mean([q["retrieved_nearest"] for q in queries])),
                   retrieval_top1=float(np.mean([q.get("retrieved_top1", math.nan) for q in queries])),
                   depth_mae=float(np.mean(maes[(scope, method)])))
        table.setdefault(scope, {}).setdefault(method, {})[delta] = row
    return table


def paired_difference(records: Sequence[dict], method: str, baseline: str, delta: int, *,
                      scope: str = POOLED, metric: str = "acc_0.1m_5deg") -> Optional[Interval]:
    """Mean over rooms of (method − baseline)'s per-room accuracy at δ, with its paired bootstrap
    interval (``experiments.stats.paired_bootstrap``); None without shared rooms."""
    per_room: Dict[str, Dict[str, float]] = {}
    for record in records:
        if record["method"] not in (method, baseline) or scope not in (POOLED, record.get("domain")):
            continue
        queries = [q for q in record["queries"] if q["delta"] == delta]
        if queries:
            key = f"{record.get('domain')}/{record['room']}"
            per_room.setdefault(key, {})[record["method"]] = float(_query_columns(queries)[metric].mean())
    shared = [k for k, v in sorted(per_room.items()) if method in v and baseline in v]
    if not shared:
        return None
    return paired_bootstrap([per_room[k][method] for k in shared], [per_room[k][baseline] for k in shared])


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


def _cell(interval: Interval, digits: int) -> str:
    return f"{_fmt(interval.mean, digits)} [{_fmt(interval.low, digits)}, {_fmt(interval.high, digits)}]"


def markdown(records: Sequence[dict], preset: LocalizationPreset) -> str:
    table, paper = summarize(records), paper_table()
    scopes = [POOLED] + [d for d in preset.domains if d in table] if len(preset.domains) > 1 else list(preset.domains)
    rigs = "; ".join(f"{d}: {TARGET_DOMAINS[d].style} style, {TARGET_DOMAINS[d].rig.name} rig at "
                     f"{TARGET_DOMAINS[d].rig.height[0]}–{TARGET_DOMAINS[d].rig.height[1]} m, "
                     f"mask {TARGET_DOMAINS[d].rig.mask}" for d in preset.domains)
    lines = [f"# Map-free localization (Table B.3), preset `{preset.name}`", "",
             f"Rooms: {len(preset.scene_seeds)} per target domain ({rigs}), layouts as quotas of the domain's "
             f"`{preset.split}` mix, one reference each; queries at random yaw in distance bands up to δ; features at "
             f"{preset.feature_height}×{preset.feature_width}; map N_t × N_r = {preset.grid_size ** 2} × {preset.num_yaws}; "
             f"retrieval `{preset.retrieval}`; N_aug = {preset.num_views}, {preset.adapt_epochs} adaptation step(s) on "
             "the reference. Each number: value [95 % bootstrap interval, rooms resampled with their queries]. "
             "Medians count a failed query as ∞. `gt_depth` maps with the rendered ground-truth depth (the pipeline's "
             "ceiling). SSL (the paper) = `pseudo_label` (ours). The paper's rows are its own numbers on real data "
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
                  "| method | domain | t_err (m) | R_err (°) | acc (0.1 m, 5°) | acc (0.2 m, 10°) | queries | failures | "
                  "retrieval top-1 / top-k | depth MAE |", "|" + "---|" * 10]
        for scope in scopes:
            for method in [m for m in preset.methods if m in table.get(scope, {})]:
                row = table[scope][method].get(delta)
                if row is None:
                    continue
                lines.append(f"| {method} | {scope} | {_cell(row['t_err_m'], 3)} | {_cell(row['R_err_deg'], 2)} | "
                             f"{_cell(row['acc_0.1m_5deg'], 2)} | {_cell(row['acc_0.2m_10deg'], 2)} | {row['n']} | "
                             f"{row['failures']} | {row['retrieval_top1']:.2f} / {row['retrieval']:.2f} | "
                             f"{row['depth_mae']:.3f} |")
        if "ours" in preset.methods and "no_adaptation" in preset.methods:
            parts = []
            for scope in scopes:
                for metric, label in (("acc_0.1m_5deg", "acc (0.1 m, 5°)"), ("acc_0.2m_10deg", "acc (0.2 m, 10°)")):
                    diff = paired_difference(records, "ours", "no_adaptation", delta, scope=scope, metric=metric)
                    if diff is not None:
                        parts.append(f"{scope} {label} {diff.mean:+.3f} [{diff.low:+.3f}, {diff.high:+.3f}]"
                                     + (" (significant)" if diff.significant else ""))
            if parts:
                lines += ["", "ours − no_adaptation, mean over rooms with a paired 95 % bootstrap interval: "
                          + "; ".join(parts) + "."]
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
    ax.set_title(f"reference ({room.domain.name} room {room.seed}, {room.layout})")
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
    for i, record in enumerate(records):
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
    """Run (or resume) every (method, domain, room) of ``preset`` into ``out``; returns all records."""

    out.mkdir(parents=True, exist_ok=True)
    units_path = out / "units.jsonl"
    # The rooms' layouts are quotas now (they were draws): units of the drawn rooms are refused.
    config_hash = io.config_hash({**preset.to_dict(), "room_layouts": "quota"})
    if fresh and units_path.exists():
        units_path.unlink()
    done = read_cells(units_path)
    stale = [c for c, r in done.items() if r.get("config_hash") != config_hash]
    if stale:
        raise SystemExit(f"error: {units_path} holds units of another config ({stale[0]}, ...); "
                         "use another --out or --fresh")
    rooms = [(domain, seed) for domain in preset.domains for seed in preset.scene_seeds]
    todo = {room: [m for m in preset.methods if cell_id(m, *room) not in done] for room in rooms}
    todo = {room: methods for room, methods in todo.items() if methods}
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
        for (domain, seed), methods in todo.items():
            room = Room.of_preset(preset, domain, seed, experiment.net_size, experiment.supersample)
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
    records = [done[cell_id(m, *room)] for room in rooms for m in preset.methods if cell_id(m, *room) in done]
    io.atomic_write_text(out / "tables.md", markdown(records, preset))
    if first_room is not None:
        mine = [r for r in records if (r["domain"], r["room"]) == (first_room.domain.name, first_room.seed)]
        figure(mine, first_room, examples, out / "queries.png")
    return records


def _nearest_translation(world, translation: np.ndarray) -> int:
    grid = world.translations[:: world.num_yaws]
    return int(np.argmin(np.linalg.norm(grid[:, :2] - np.asarray(translation)[None, :2], axis=1)))


def compare_retrieval(preset: LocalizationPreset, out: Path, *, progress: bool = True,
                      weights: Optional[Path] = None) -> dict:
    """Which global descriptor retrieves the nearest map translation more often (validation rooms).

    For every (domain, room) of ``preset`` (pass validation seeds) and both map depths —
    ground truth and the source network's (``no_adaptation``) — the map is built once per
    descriptor of ``retrieval.DESCRIPTORS``, and each query is retrieved
    (``pipeline.retrieve``): a hit at top-1 when the first candidate's translation is the
    map translation nearest the query's true position, at top-k when it is among the
    ``preset.top_k``. Writes ``<out>/retrieval.json`` and ``retrieval.md``; returns
    ``{depth: {scope: {descriptor: {"top1", "topk", "n"}}}}`` (scopes: each domain, pooled).
    """
    experiment = Experiment(preset, progress=progress, weights=weights)
    hits: Dict[Tuple[str, str, str], List[Tuple[bool, bool]]] = {}
    rooms = [(domain, seed) for domain in preset.domains for seed in preset.scene_seeds]
    for domain, seed in tqdm(rooms, desc="rooms", disable=not progress, dynamic_ncols=True):
        room = Room.of_preset(preset, domain, seed, experiment.net_size, experiment.supersample)
        for depth_name in (GT_DEPTH, "no_adaptation"):
            depth, _ = experiment.depth(depth_name, room)
            for descriptor in retrieval.DESCRIPTORS:
                config = localization_config(preset, retrieval=descriptor)
                world = build_map(room.image, depth, config, network=experiment.network)
                for image, (_, translation) in zip(room.query_images, room.query_poses):
                    nearest = _nearest_translation(world, translation)
                    found = np.asarray(retrieve(image, world, config)) // world.num_yaws
                    for scope in (domain, POOLED):
                        hits.setdefault((depth_name, scope, descriptor), []).append(
                            (bool(found[0] == nearest), bool(nearest in set(found.tolist()))))
    result: dict = {}
    for (depth_name, scope, descriptor), values in hits.items():
        values = np.asarray(values, float)
        result.setdefault(depth_name, {}).setdefault(scope, {})[descriptor] = {
            "top1": float(values[:, 0].mean()), "topk": float(values[:, 1].mean()), "n": int(len(values))}
    lines = [f"# Global retrieval: nearest map translation retrieved (rooms {list(preset.scene_seeds)} of "
             f"{', '.join(preset.domains)}; k = {preset.top_k}; map {preset.grid_size ** 2} × {preset.num_yaws})", "",
             "| map depth | scope | descriptor | top-1 | top-k | queries |", "|---|---|---|---|---|---|"]
    for depth_name, scopes in result.items():
        for scope, descriptors in scopes.items():
            for descriptor, row in descriptors.items():
                lines.append(f"| {depth_name} | {scope} | {descriptor} | {row['top1']:.3f} | {row['topk']:.3f} | "
                             f"{row['n']} |")
    out.mkdir(parents=True, exist_ok=True)
    io.atomic_write_text(out / "retrieval.json", json.dumps({"config": preset.to_dict(), "result": result}, indent=1))
    io.atomic_write_text(out / "retrieval.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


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
    parser.add_argument("--domains", help=f"comma-separated target domains ({','.join(TARGET_DOMAINS)})")
    parser.add_argument("--split", choices=TARGET_SPLITS, help="whose layout mix the rooms draw from")
    parser.add_argument("--retrieval", choices=retrieval.DESCRIPTORS, help="the global descriptor")
    parser.add_argument("--rooms", type=int, help="reference rooms per domain")
    parser.add_argument("--queries", type=int, help="queries per distance band per room")
    parser.add_argument("--feature-size", help="HxW of the images for local features")
    parser.add_argument("--adapt-epochs", type=int, help="adaptation steps on the reference")
    parser.add_argument("--weights", type=Path, help="a source checkpoint file to use instead of the preset's")
    parser.add_argument("--validation", action="store_true", help="rooms of held-out seeds (for choosing settings)")
    parser.add_argument("--compare-retrieval", action="store_true",
                        help="measure thumbnail vs network retrieval on validation rooms (implies --validation)")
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
    if args.domains:
        domains = tuple(d.strip() for d in args.domains.split(",") if d.strip())
        bad = [d for d in domains if d not in TARGET_DOMAINS]
        if not domains or bad or len(set(domains)) != len(domains):
            raise SystemExit(f"error: --domains must name distinct domains of {', '.join(TARGET_DOMAINS)}, "
                             f"got {args.domains!r}")
        changes["domains"] = domains
    for name in ("split", "retrieval"):
        if getattr(args, name):
            changes[name] = getattr(args, name)
    rooms = args.rooms if args.rooms is not None else len(preset.scene_seeds)
    if rooms < 1:
        raise SystemExit(f"error: --rooms must be positive, got {rooms}")
    validation = args.validation or args.compare_retrieval
    offset = VALIDATION_SEED_OFFSET if validation else 0
    changes["scene_seeds"] = tuple(range(offset, offset + rooms))
    if args.queries is not None:
        if args.queries < 1:
            raise SystemExit(f"error: --queries must be positive, got {args.queries}")
        changes["queries_per_distance"] = args.queries
    if args.feature_size:
        changes["feature_height"], changes["feature_width"] = _parse_size(args.feature_size)
    if args.adapt_epochs is not None:
        if args.adapt_epochs < 1:
            raise SystemExit(f"error: --adapt-epochs must be positive, got {args.adapt_epochs}")
        changes["adapt_epochs"] = args.adapt_epochs
    preset = preset.replace(**changes)
    out = Path(args.out) if args.out else REPO_ROOT / "results" / (f"localization-{preset.name}"
                                                                  + ("-validation" if validation else ""))
    enable_compilation_cache()
    start = time.perf_counter()
    if args.compare_retrieval:
        compare_retrieval(preset, out, progress=not args.no_progress, weights=args.weights)
        print(f"wrote {out / 'retrieval.md'} ({time.perf_counter() - start:.0f} s)")
        return 0
    records = run(preset, out, progress=not args.no_progress, fresh=args.fresh, weights=args.weights)
    print(markdown(records, preset))
    print(f"wrote {out / 'tables.md'} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
