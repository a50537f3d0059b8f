"""``python -m experiments.navigation``: exploration and mapping on fixed trajectories (Table B.1).

The paper's second application (§4.1, supplementary A.2 / B.2), issue 21, in two tasks.

**(b) SLAM with a fixed trajectory** (task ``fixed``): per floor
plan (``pcal_jax.data.floorplan``, a few target-style rooms joined by doorways) one trajectory
is recorded once — a scripted tour of every room (``pcal_jax.tasks.mapping.agent``: planned on
the true free space, Habitat-like actions, collisions against the mesh, noisy odometry) — and
replayed for every method: the source network is calibrated on the first ``calibration_frames``
panoramas (N_aug views each, one epoch, the library's ``make_adapter`` / ``run_protocol``), then
predicts depth for every frame, and the mapper fuses those depths at the odometry poses into an
occupancy grid. Each map is scored against the floor plan rasterised from the mesh (Chamfer of
occupied cells, PSNR, explored area) and against the map the same mapper makes from
ground-truth depth (``gt_depth``, also a row: the mapper's own ceiling).

**(a) Exploration** (task ``explore``): every method drives its own frontier agent
(``pcal_jax.tasks.mapping.explore``: frontiers on its own estimated map, ``MCP_Geometric``
paths, replanning every step), rendering its panoramas along its own path and mapping with its
own depth. Before calibration every method *is* the source network, so the first
``calibration_frames`` steps are the no-adaptation agent's, run once per floor plan and cached;
each method calibrates on those frames (the same ``Navigator.calibrate`` as the fixed task),
re-maps them with its calibrated network and explores on from there. Scored per episode:
explored area (Active Neural SLAM's measure: the true free floor that the true depth at the
visited true poses shows, see ``explore.explored_on_truth``) and collisions (forward moves the
TRUE mesh stopped). ``gt_depth`` is the agent fed ground-truth depth from the start.

One JSON line per finished (task, floor plan, method) unit in ``<out>/units.jsonl``; rerunning the
command resumes (a torn last line is dropped and its unit rerun), ``--fresh`` starts over. Episodes
(panoramas, depth, poses) are cached in ``<out>/episodes/``. Writes ``<out>/table.md`` (Table
B.1's layout, the paper's rows beside ours, labelled as the paper's), ``<out>/maps.png`` (fixed
trajectories) and ``<out>/explore_maps.png`` (each agent's final map and its true path).

Examples::

    python -m experiments.navigation --preset smoke --out results/navigation-smoke
    python -m experiments.navigation                      # default preset, results/navigation-default
    python -m experiments.navigation --tasks explore      # the exploration table only
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from experiments import REPO_ROOT, enable_compilation_cache, report
from experiments.configs import get_config as get_sweep_config
from experiments.pretrain import ensure_source_checkpoint
from pcal_jax import adapt, io, protocols
from pcal_jax.checkpoint import load_checkpoint
from pcal_jax.config import override
from pcal_jax.data import DATA_PRESETS
from pcal_jax.data.floorplan import make_floorplan
from pcal_jax.methods import METHODS, get_method
from pcal_jax.model import make_model
from pcal_jax.tasks import mapping

__all__ = ["NavConfig", "PRESETS", "TASKS", "get_config", "plan_units", "unit_task", "run", "main", "PAPER_NAMES"]

NAV_METHODS = ("no_adaptation", "flip", "mask", "pseudo_label", "ours")
REFERENCE = "gt_depth"  # the mapper fed ground-truth depth: not a method, the map's ceiling
EPISODE_VERSION = 1  # bump when the floor plans, the tour or the renderer's use here change
EXPLORE_VERSION = 2  # bump when the frontier agent or the exploration loop changes
TASKS = ("fixed", "explore")
# NavConfig fields only the exploration task reads: left out of the fixed task's hash, so
# adding the exploration task kept the fixed-trajectory units already run valid.
EXPLORE_FIELDS = ("tasks", "explore_steps", "replan_every", "explore_max_range")
# Our method ids -> the method column of experiments/paper/other_tables.csv.
PAPER_NAMES = {"no_adaptation": "No Adaptation", "flip": "Flip Consistency", "mask": "Mask Consistency",
               "pseudo_label": "Pseudo Labelling", "ours": "Ours"}


@dataclasses.dataclass(frozen=True)
class NavConfig:
    """One navigation experiment.

    sweep_preset: the ``experiments.configs`` preset whose network (model + pretraining
      preset), image size (its data preset) and adaptation config are used.
    floorplans: floor-plan seeds (one episode each). steps: poses per episode.
    calibration_frames: the first frames a method calibrates on (the paper's N_fwd = 25).
    num_views: N_aug per calibration image (the paper's 10).
    cell: map cell (m). Mapper and agent fields: ``MapperConfig`` / ``AgentConfig`` (defaults).
    odometry_seed, adapt_seed: the odometry noise and the adaptation's randomness.
    tasks: which of ``fixed`` (Table B.1 b) and ``explore`` (Table B.1 a) to run.
    explore_steps: poses per exploration episode (the first ``calibration_frames`` shared).
    replan_every: the frontier agent's steps between replans (``ExploreConfig``; the rest of
      that config is its defaults).
    explore_max_range: the exploring agent's mapper range (m; hits beyond it ignored, rays carved
      this far), also the sensor footprint of its explored area: Active Neural SLAM's vision
      range (64 cells of 5 cm). With the fixed task's 8 m, a network's short floor depth puts
      phantom obstacles (an end point above the band's floor) all round the agent's first
      view and seals it: the source network's agent then saw no frontier and never moved
      (floor plan 0: 0 m travelled, 17 m² explored; 3.2 m: see BENCHMARKS.md).
    adapt_overrides: ``(dotted name, value)`` changes to the sweep preset's ``AdaptConfig``.
    """

    preset: str
    sweep_preset: str
    floorplans: Tuple[int, ...]
    steps: int
    calibration_frames: int = 25
    num_views: int = 10
    methods: Tuple[str, ...] = NAV_METHODS
    style: str = "target"
    cell: float = 0.1
    max_range: float = 8.0
    camera_height: float = 1.2
    odometry_seed: int = 0
    adapt_seed: int = 0
    # Changes to the sweep preset's AdaptConfig for every method: the official batch of 4 and
    # learning rate 1e-5, chosen on a held-out floor plan (seed 100; docs/decisions.md entry 27):
    # the default preset's one image per step at 1e-4 is for scenes of 6 images, and over 25
    # frames it drifts (ours' depth MAE 0.42 m there against no adaptation's 0.33 m; 0.30 m so; measured
    # with the source network shipped before its retraining, 0c62f111).
    adapt_overrides: Tuple[Tuple[str, Any], ...] = (("batch_size", 4), ("learning_rate", 1e-5))
    tasks: Tuple[str, ...] = TASKS
    explore_steps: int = 300
    replan_every: int = 1
    explore_max_range: float = 3.2

    def __post_init__(self):
        if not self.tasks or any(t not in TASKS for t in self.tasks) or len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"NavConfig.tasks: give distinct tasks among {', '.join(TASKS)}, got {self.tasks}")
        if isinstance(self.explore_steps, bool) or not isinstance(self.explore_steps, int) or \
                not self.calibration_frames < self.explore_steps:
            raise ValueError(f"NavConfig needs calibration_frames < explore_steps (an int), got "
                             f"{self.calibration_frames}, {self.explore_steps!r}")
        mapping.ExploreConfig(replan_every=self.replan_every)  # checks it
        mapping.MapperConfig(max_range=self.explore_max_range)  # checks it
        unknown = [m for m in self.methods if m not in PAPER_NAMES]
        if unknown or not self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"NavConfig.methods: give distinct ids among {', '.join(PAPER_NAMES)}, got {self.methods}")
        if not self.floorplans or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.floorplans):
            raise ValueError(f"NavConfig.floorplans must be non-negative ints, got {self.floorplans!r}")
        if not 1 <= self.calibration_frames < self.steps:
            raise ValueError(f"NavConfig needs 1 <= calibration_frames < steps, got {self.calibration_frames}, {self.steps}")
        if self.num_views < 1:
            raise ValueError(f"NavConfig.num_views must be >= 1, got {self.num_views}")

    def replace(self, **changes) -> "NavConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    # Seconds of work: one small floor, 24 poses (40 exploring) at the smoke network's 32 × 64,
    # 4 calibration frames with 2 views each. Tested end to end.
    "smoke": NavConfig(preset="smoke", sweep_preset="smoke", floorplans=(1,), steps=24, calibration_frames=4,
                       num_views=2, explore_steps=40),
    # The paper's protocol (500 steps, N_fwd = 25, N_aug = 10) on two floors, at 64 × 128.
    # Exploration: 300 steps — on these 45–76 m² floors the ground-truth-depth agent has seen
    # 96 % of its 300-step area by step 150 (floor plan 0), so more steps add cost, not contrast.
    "default": NavConfig(preset="default", sweep_preset="default", floorplans=(0, 1), steps=500),
}


def get_config(preset: str) -> NavConfig:
    if preset not in PRESETS:
        raise SystemExit(f"error: unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    return PRESETS[preset]


def config_hash(config: NavConfig, task: str = "fixed") -> str:
    """The hash a finished unit of ``task`` carries: the experiment's fields that task reads,
    the mapper's and the agent's configs (and the frontier agent's for ``explore``)."""
    nav = config.to_dict()
    if task == "fixed":
        nav = {k: v for k, v in nav.items() if k not in EXPLORE_FIELDS}
    elif task == "explore":
        nav = {k: v for k, v in nav.items() if k not in ("steps", "tasks", "methods")}  # a unit is one method's
    else:
        raise ValueError(f"config_hash: unknown task {task!r}; tasks are {TASKS}")
    payload = {"nav": nav, "mapper": dataclasses.asdict(mapper_config(config)),
               "agent": dataclasses.asdict(mapping.AgentConfig()), "episode_version": EPISODE_VERSION}
    if task == "explore":
        payload.update(explore=dataclasses.asdict(explore_config(config)), explore_version=EXPLORE_VERSION,
                       explore_mapper=dataclasses.asdict(explore_mapper(config)))
    return io.config_hash(payload)


def explore_mapper(config: NavConfig) -> mapping.MapperConfig:
    """The exploring agent's mapper: the fixed task's with ``explore_max_range``."""
    return dataclasses.replace(mapper_config(config), max_range=config.explore_max_range)


def explore_config(config: NavConfig) -> mapping.ExploreConfig:
    return mapping.ExploreConfig(replan_every=config.replan_every)


def mapper_config(config: NavConfig) -> mapping.MapperConfig:
    return mapping.MapperConfig(camera_height=config.camera_height, max_range=config.max_range)


def plan_units(config: NavConfig) -> List[str]:
    """Unit ids in run order: ``plan<seed>/<method>`` (fixed trajectory), then
    ``plan<seed>/explore/<method>`` (exploration); the ground-truth-depth reference first."""
    names = (REFERENCE,) + config.methods
    units = []
    if "fixed" in config.tasks:
        units += [f"plan{seed}/{name}" for seed in config.floorplans for name in names]
    if "explore" in config.tasks:
        units += [f"plan{seed}/explore/{name}" for seed in config.floorplans for name in names]
    return units


def unit_task(unit: str) -> str:
    """``explore`` or ``fixed``: the task of a unit id."""
    return "explore" if unit.count("/") == 2 else "fixed"


# --------------------------------------------------------------------------------------
# Work.
# --------------------------------------------------------------------------------------


class Navigator:
    """What the units share: the network, the compiled steps, episodes and true maps."""

    def __init__(self, config: NavConfig, out: Path, *, progress: bool = True, weights: Optional[Path] = None):

        self.config, self.out, self.progress = config, out, progress
        self.sweep = get_sweep_config(config.sweep_preset)
        data = DATA_PRESETS[self.sweep.data]
        self.height, self.width, self.supersample = data.height, data.width, data.supersample
        self.model = make_model(self.sweep.model)
        if weights is not None:  # e.g. the shipped network while its pretraining preset is being changed
            checkpoint = load_checkpoint(weights, config=self.model.config)
        else:
            checkpoint = ensure_source_checkpoint(self.sweep.pretrain_preset, progress=progress)
        if checkpoint.config != self.model.config:
            raise SystemExit(f"error: pretrain preset {self.sweep.pretrain_preset!r} gives a {checkpoint.config} "
                             f"network, but sweep preset {self.sweep.preset!r} asks for {self.sweep.model!r}")
        self.variables = checkpoint.variables
        self.checkpoint_sha256 = checkpoint.metadata.get("content_sha256")
        self.predict = adapt.make_predict(self.model)
        self._episodes: Dict[int, tuple] = {}
        self._adapters: Dict[str, tuple] = {}
        self._worlds: Dict[int, tuple] = {}
        self._floors: Dict[int, tuple] = {}

    # ---- episodes and truth

    def mapper_config(self) -> mapping.MapperConfig:
        return mapper_config(self.config)

    def episode_key(self, seed: int) -> str:
        return io.config_hash({"seed": seed, "style": self.config.style, "steps": self.config.steps,
                               "size": [self.height, self.width, self.supersample],
                               "camera_height": self.config.camera_height, "odometry_seed": self.config.odometry_seed,
                               "agent": dataclasses.asdict(mapping.AgentConfig()), "version": EPISODE_VERSION})

    def floor(self, seed: int):
        """(Floorplan, GridSpec, TrueMap) of floor plan ``seed``."""
        if seed not in self._floors:
            plan = make_floorplan(seed, style=self.config.style)
            bounds = plan.scene.mesh.bounds
            spec = mapping.grid_for_bounds(bounds[0, :2], bounds[1, :2], self.config.cell)
            mc = self.mapper_config()
            truth = mapping.true_map(plan.scene.mesh, spec, mc.obstacle_low, mc.obstacle_high)
            self._floors[seed] = (plan, spec, truth)
        return self._floors[seed]

    def episode(self, seed: int):
        """(Floorplan, Episode, GridSpec, TrueMap) of floor plan ``seed`` (cached on disk)."""
        if seed in self._episodes:
            return self._episodes[seed]
        plan, spec, truth = self.floor(seed)
        path = self.out / "episodes" / f"plan{seed}-{self.episode_key(seed)}.npz"
        try:
            arrays, _ = io.load_arrays(path)
            trajectory = mapping.Trajectory(arrays["poses"], arrays["odometry"], arrays["actions"], arrays["collisions"])
            episode = mapping.Episode(trajectory, arrays["images"], arrays["depths"])
        except (FileNotFoundError, io.CorruptFileError, KeyError):
            bar = tqdm(total=self.config.steps, desc=f"render plan{seed}", unit="pano", disable=not self.progress,
                       leave=False)
            episode = mapping.record_episode(plan, steps=self.config.steps, height=self.height, width=self.width,
                                             camera_height=self.config.camera_height, supersample=self.supersample,
                                             odometry_seed=self.config.odometry_seed,
                                             progress=lambda done, total: bar.update(1))
            bar.close()
            t = episode.trajectory
            io.save_arrays(path, {"poses": t.poses, "odometry": t.odometry, "actions": t.actions,
                                  "collisions": t.collisions, "images": episode.images, "depths": episode.depths},
                           metadata={"floorplan": seed, "key": self.episode_key(seed)})
        self._episodes[seed] = (plan, episode, spec, truth)
        return self._episodes[seed]

    def fuse(self, depths: np.ndarray, poses: np.ndarray, spec):
        return mapping.tri_state(mapping.fuse(jnp.asarray(depths, jnp.float32), jnp.asarray(poses, jnp.float32),
                                              spec, self.mapper_config()))

    # ---- depth per method

    def depths(self, method_name: str, images: np.ndarray) -> Tuple[np.ndarray, dict]:
        """Predicted depth (T, H, W) of every frame after calibrating on the first frames."""
        state, info = self.calibrate(method_name, images[:self.config.calibration_frames])
        return self.predict_depths(state, images), info

    def calibrate(self, method_name: str, images: np.ndarray) -> Tuple[Any, dict]:
        """The method's adaptation state after calibrating on ``images`` (N, H, W, 3) uint8 (the
        frames an agent cached: one online pass, the library's ``run_protocol``); both tasks
        use it. A method that does not update returns the source state."""

        if method_name not in self._adapters:  # compiled once, reused on every floor plan
            prefix = method_name + "."
            method = get_method(method_name, {k[len(prefix):]: v for k, v in self.sweep.method_params
                                              if k.startswith(prefix)})
            adapt_config = override(self.sweep.adapt, {**dict(self.config.adapt_overrides),
                                                        "views.num_views": self.config.num_views})
            self._adapters[method_name] = (method, adapt_config, adapt.make_adapter(method, self.model, adapt_config))
        method, adapt_config, adapter = self._adapters[method_name]
        state, info = adapter.init(self.variables), {"steps": 0, "mean_loss": None}
        frames = np.asarray(images, np.float32) / 255.0
        if method.updates != "none":
            n = len(frames)
            result = protocols.run_protocol(adapter.step, self.predict, state, frames, np.zeros(n, np.int64),
                                            protocols.PROTOCOLS["online"], adapt_config, requires=method.requires,
                                            seed=self.config.adapt_seed)
            state = result.state
            losses = [log["loss"] for log in result.logs if np.isfinite(log.get("loss", np.nan))]
            info = {"steps": len(result.logs), "mean_loss": float(np.mean(losses)) if losses else None,
                    "skipped_updates": int(result.state.skipped)}
        return state, info

    def predict_depths(self, state, images: np.ndarray) -> np.ndarray:
        """Depth (T, H, W) float32 of ``images`` (T, H, W, 3) uint8 with adaptation ``state``:
        one frame (the exploring agent's step) at batch 1, more in padded batches of 16 (one
        trace per shape)."""
        frames = np.asarray(images, np.float32) / 255.0
        if len(frames) == 1:
            return np.asarray(self.predict(state, jnp.asarray(frames)), np.float32)
        out = []
        for idx, weights in protocols.padded_batches(np.arange(len(frames)), 16):
            pred = np.asarray(self.predict(state, jnp.asarray(frames[idx])))
            out.extend(pred[weights > 0])
        return np.stack(out).astype(np.float32)

    def run_unit(self, unit: str) -> Tuple[dict, np.ndarray]:
        if unit_task(unit) == "explore":
            return self.run_exploration(unit)
        start = time.perf_counter()
        plan_name, method_name = unit.split("/")
        seed = int(plan_name[len("plan"):])
        plan, episode, spec, truth = self.episode(seed)
        poses = episode.trajectory.odometry
        info: dict = {}
        if method_name == REFERENCE:
            depths = episode.depths
        else:
            depths, info = self.depths(method_name, episode.images)
        image = self.fuse(depths, poses, spec)
        reference = image if method_name == REFERENCE else self.map_image(f"plan{seed}/{REFERENCE}")
        occupied = mapping.occupied_points(image == 1.0, spec)
        later = slice(self.config.calibration_frames, None)
        gt = episode.depths[later]
        valid = gt > 0
        record = {
            "cell": unit, "floorplan": seed, "method": method_name,
            "chamfer_m": mapping.chamfer(occupied, mapping.occupied_points(truth.occupied, spec)),
            "chamfer_gt_depth_m": mapping.chamfer(occupied, mapping.occupied_points(reference == 1.0, spec)),
            "psnr": mapping.psnr(image, truth.image(), truth.inside),
            "psnr_gt_depth": mapping.psnr(image, reference, truth.inside),
            "explored_area_m2": mapping.explored_area(image, spec),
            "floor_area_m2": truth.floor_area,
            "collisions": int(episode.trajectory.collisions.sum()),
            "steps": self.config.steps,
            "depth_mae_after_calibration": float(np.abs(depths[later] - gt)[valid].mean()),
            "odometry_drift_m": float(np.linalg.norm(episode.trajectory.odometry[-1, :2] - episode.trajectory.poses[-1, :2])),
            **{f"calibration_{k}": v for k, v in info.items()},
            "wall_s": round(time.perf_counter() - start, 3),
            "config_hash": config_hash(self.config),
            "checkpoint_sha256": self.checkpoint_sha256,
        }
        io.save_arrays(self.map_path(unit), {"map": image, "truth": truth.occupied, "inside": truth.inside},
                       metadata={"unit": unit, "origin": spec.origin, "cell": spec.cell})
        return record, image

    # ---- exploration

    def world(self, seed: int):
        """(PanoramaCache, CollisionChecker, start pose (3,)) of floor plan ``seed``: the renderer
        every method's agent shares (a pose one agent rendered is not rendered again)."""
        if seed not in self._worlds:
            plan, _, _ = self.floor(seed)
            agent = mapping.AgentConfig()
            checker = mapping.CollisionChecker(plan.scene.mesh, agent)
            cache = mapping.PanoramaCache(plan.scene, height=self.height, width=self.width,
                                          camera_height=self.config.camera_height, supersample=self.supersample,
                                          capacity=3000)
            start = np.append(mapping.open_point(plan.rooms, checker), 0.0)  # where the fixed tour starts
            self._worlds[seed] = (cache, checker, start)
        return self._worlds[seed]

    def _explore(self, seed: int, depth_fn, steps: int, prefix=None, desc: str = ""):
        cache, checker, start = self.world(seed)
        _, spec, _ = self.floor(seed)
        bar = tqdm(total=steps, desc=desc or f"explore plan{seed}", unit="step", disable=not self.progress, leave=False)

        def progress(done, total):
            bar.update(done - bar.n)

        result = mapping.explore(cache, checker, start, depth_fn, steps=steps, spec=spec, mapper=explore_mapper(self.config),
                                 config=explore_config(self.config), odometry_seed=self.config.odometry_seed,
                                 prefix=prefix, progress=progress)
        bar.close()
        return result

    def explore_prefix(self, seed: int) -> "mapping.Exploration":
        """The first ``calibration_frames`` steps of exploration: the source network's agent, the
        same for every method (none has calibrated yet); cached on disk per source network."""
        c = self.config
        key = io.config_hash({"seed": seed, "style": c.style, "size": [self.height, self.width, self.supersample],
                              "cell": c.cell, "camera_height": c.camera_height, "odometry_seed": c.odometry_seed,
                              "frames": c.calibration_frames, "agent": dataclasses.asdict(mapping.AgentConfig()),
                              "mapper": dataclasses.asdict(explore_mapper(c)),
                              "explore": dataclasses.asdict(explore_config(c)), "version": EXPLORE_VERSION,
                              "checkpoint": self.checkpoint_sha256})
        path = self.out / "episodes" / f"explore-prefix-plan{seed}-{key}.npz"
        try:
            arrays, _ = io.load_arrays(path)
            trajectory = mapping.Trajectory(arrays["poses"], arrays["odometry"], arrays["actions"], arrays["collisions"])
            return mapping.Exploration(trajectory, arrays["images"], arrays["depths"], arrays["predicted"],
                                       arrays["goals"])
        except (FileNotFoundError, io.CorruptFileError, KeyError):
            pass
        source = self.calibrate("no_adaptation", np.zeros((0, self.height, self.width, 3), np.uint8))[0]
        prefix, _ = self._explore(seed, lambda images, _: self.predict_depths(source, images),
                                  self.config.calibration_frames, desc=f"explore plan{seed} (first frames)")
        t = prefix.trajectory
        io.save_arrays(path, {"poses": t.poses, "odometry": t.odometry, "actions": t.actions,
                              "collisions": t.collisions, "images": prefix.images, "depths": prefix.depths,
                              "predicted": prefix.predicted, "goals": prefix.goals},
                       metadata={"floorplan": seed, "key": key})
        return prefix

    def run_exploration(self, unit: str) -> Tuple[dict, np.ndarray]:
        """One method's exploration episode on one floor plan (unit ``plan<seed>/explore/<method>``)."""
        start_time = time.perf_counter()
        plan_name, _, method_name = unit.split("/")
        seed = int(plan_name[len("plan"):])
        plan, spec, truth = self.floor(seed)
        cache, _, _ = self.world(seed)
        renders_before = cache.misses
        steps, n = self.config.explore_steps, self.config.calibration_frames
        info: dict = {}
        if method_name == REFERENCE:
            result, state = self._explore(seed, lambda images, depths: depths, steps, desc=f"explore {unit}")
        else:
            prefix = self.explore_prefix(seed)
            adapted, info = self.calibrate(method_name, prefix.images)
            result, state = self._explore(seed, lambda images, _: self.predict_depths(adapted, images), steps,
                                          prefix=prefix, desc=f"explore {unit}")
        image = mapping.tri_state(state)
        t = result.trajectory
        mc = explore_mapper(self.config)
        free = truth.inside & ~truth.occupied
        later = slice(n, None)
        valid = result.depths[later] > 0
        moves = np.linalg.norm(np.diff(t.poses[:, :2], axis=0), axis=1)
        record = {
            "cell": unit, "floorplan": seed, "method": method_name, "task": "explore",
            "explored_area_m2": mapping.explored_on_truth(result.depths, t.poses, spec, mc, free),
            "explored_area_half_m2": mapping.explored_on_truth(result.depths[:steps // 2], t.poses[:steps // 2], spec,
                                                               mc, free),
            "estimated_free_area_m2": mapping.explored_area(image, spec),
            "floor_area_m2": truth.floor_area,
            "collisions": int(t.collisions.sum()),
            "forward_actions": int(np.sum(t.actions == 0)),
            "path_length_m": float(moves.sum()),
            "steps": steps,
            "depth_mae_after_calibration": float(np.abs(result.predicted[later] - result.depths[later])[valid].mean()),
            "odometry_drift_m": float(np.linalg.norm(t.odometry[-1, :2] - t.poses[-1, :2])),
            "renders": int(cache.misses - renders_before),
            **{f"calibration_{k}": v for k, v in info.items()},
            "wall_s": round(time.perf_counter() - start_time, 3),
            "config_hash": config_hash(self.config, "explore"),
            "checkpoint_sha256": self.checkpoint_sha256,
        }
        io.save_arrays(self.map_path(unit), {"map": image, "truth": truth.occupied, "inside": truth.inside,
                                             "poses": t.poses, "odometry": t.odometry, "collisions": t.collisions},
                       metadata={"unit": unit, "origin": spec.origin, "cell": spec.cell})
        return record, image

    def map_path(self, unit: str) -> Path:
        return map_path(self.out, unit)

    def map_image(self, unit: str) -> np.ndarray:
        arrays, _ = io.load_arrays(self.map_path(unit))
        return arrays["map"]


def map_path(out: Path, unit: str) -> Path:
    return out / "maps" / (unit.replace("/", "_") + ".npz")


# --------------------------------------------------------------------------------------
# Reporting.
# --------------------------------------------------------------------------------------


def paper_rows(path: Path = REPO_ROOT / "experiments" / "paper" / "other_tables.csv") -> Dict[str, Dict[str, float]]:
    """The paper's Table B.1 by its method name: area_m2, collisions (B.1a), psnr (B.1b)."""
    rows: Dict[str, Dict[str, float]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row["table"] in ("B.1a", "B.1b"):
                rows.setdefault(row["method"], {})[row["metric"]] = float(row["value"])
    return rows


def _mean(records: Sequence[dict], key: str) -> float:
    values = [r[key] for r in records if r.get(key) is not None]
    return float(np.mean(values)) if values else float("nan")


def _label(name: str) -> str:
    return "ground-truth depth (reference)" if name == REFERENCE else METHODS[name].label


def format_explore_table(records: Sequence[dict], config: NavConfig) -> List[str]:
    """Table B.1 (a)'s layout for the exploration units (means over floor plans)."""
    by_method: Dict[str, List[dict]] = {}
    for r in records:
        by_method.setdefault(r["method"], []).append(r)
    plans = sorted({r["floorplan"] for r in records})
    lines = [
        f"## Table B.1 (a) layout: exploration — ours, preset `{config.preset}`",
        "",
        f"Floor plans {plans} ({config.style} style), one episode of {config.explore_steps} poses per method and "
        f"floor plan, each method's own frontier agent (replanning every {config.replan_every} step(s)); the first "
        f"{config.calibration_frames} steps are the source network's (shared), calibration on their frames with "
        f"N_aug = {config.num_views}; means over floor plans. Explored area: true free floor seen by the true depth "
        "from the visited poses (Active Neural SLAM's measure); also at half the steps. Collisions: forward moves "
        "the true mesh stopped. Estimated free area: the agent's own map's known-free area (over-long depth "
        "inflates it). Depth MAE over the steps after calibration.",
        "",
        "| method | explored area (m²) | at half the steps (m²) | collisions | estimated free area (m²) "
        "| path length (m) | depth MAE (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in (REFERENCE,) + tuple(config.methods):
        rows = by_method.get(name)
        if rows:
            lines.append(f"| {_label(name)} | {_mean(rows, 'explored_area_m2'):.2f} | "
                         f"{_mean(rows, 'explored_area_half_m2'):.2f} | {_mean(rows, 'collisions'):.1f} | "
                         f"{_mean(rows, 'estimated_free_area_m2'):.2f} | {_mean(rows, 'path_length_m'):.1f} | "
                         f"{_mean(rows, 'depth_mae_after_calibration'):.3f} |")
    if "ours" in by_method and "no_adaptation" in by_method:
        pairs = [(o, n) for o in by_method["ours"] for n in by_method["no_adaptation"] if o["floorplan"] == n["floorplan"]]
        more = sum(o["explored_area_m2"] >= n["explored_area_m2"] for o, n in pairs)
        fewer = sum(o["collisions"] <= n["collisions"] for o, n in pairs)
        lines += ["", f"Ours vs no adaptation, per floor plan: at least as much explored area on {more}/{len(pairs)}, "
                  f"no more collisions on {fewer}/{len(pairs)}."]
    return lines + [""]


def format_table(records: Sequence[dict], config: NavConfig) -> str:
    """Table B.1's layout: ours (means over floor plans; exploration, then the fixed
    trajectory), then the paper's rows, labelled."""

    explore = [r for r in records if r.get("task") == "explore"]
    records = [r for r in records if r.get("task", "fixed") == "fixed"]
    by_method: Dict[str, List[dict]] = {}
    for r in records:
        by_method.setdefault(r["method"], []).append(r)
    plans = sorted({r["floorplan"] for r in records})
    lines = format_explore_table(explore, config) if explore else []
    if records:
        lines += [
            f"## Table B.1 (b) layout: SLAM with a fixed trajectory — ours, preset `{config.preset}`",
            "",
            f"Floor plans {plans} ({config.style} style), {config.steps} poses each, calibration on the first "
            f"{config.calibration_frames} frames with N_aug = {config.num_views}; means over floor plans. Explored area "
            "is the known-free area of the map from the fixed trajectory (the paper's comes from each method's own "
            "exploration: table (a) above); collisions are the recorded trajectory's, the same for every method. "
            "PSNR and Chamfer against the floor plan rasterised from the mesh; \"vs GT-depth map\" against the map "
            "the same mapper makes from ground-truth depth.",
            "",
            "| method | explored area (m²) | collisions | grid-map PSNR (dB) | PSNR vs GT-depth map (dB) "
            "| Chamfer (m) | Chamfer vs GT-depth map (m) | depth MAE (m) |",
            "|---|---|---|---|---|---|---|---|",
        ]
    for name in (REFERENCE,) + tuple(config.methods) if records else ():
        rows = by_method.get(name)
        if not rows:
            continue
        label = _label(name)
        psnr_gt = "—" if name == REFERENCE else f"{_mean(rows, 'psnr_gt_depth'):.2f}"
        chamfer_gt = "—" if name == REFERENCE else f"{_mean(rows, 'chamfer_gt_depth_m'):.3f}"
        lines.append(f"| {label} | {_mean(rows, 'explored_area_m2'):.2f} | {_mean(rows, 'collisions'):.0f} | "
                     f"{_mean(rows, 'psnr'):.2f} | {psnr_gt} | {_mean(rows, 'chamfer_m'):.3f} | {chamfer_gt} | "
                     f"{_mean(rows, 'depth_mae_after_calibration'):.3f} |")
    paper = paper_rows()
    lines += ["", "**The paper's numbers** (Table B.1, real Habitat/Gibson scenes with Active Neural SLAM; area and "
              "collisions from (a) exploration, PSNR from (b) SLAM with a fixed trajectory), not ours:", "",
              "| method (paper) | explored area (m²) | collisions | grid-map PSNR (dB) |", "|---|---|---|---|"]
    for name in config.methods:
        row = paper.get(PAPER_NAMES[name], {})
        lines.append(f"| {PAPER_NAMES[name]} | {row.get('area_m2', float('nan')):.2f} | "
                     f"{row.get('collisions', float('nan')):.0f} | {row.get('psnr', float('nan')):.2f} |")
    if "ours" in by_method and "no_adaptation" in by_method:
        pairs = [(o, n) for o in by_method["ours"] for n in by_method["no_adaptation"] if o["floorplan"] == n["floorplan"]]
        better_c = sum(o["chamfer_m"] < n["chamfer_m"] for o, n in pairs)
        better_p = sum(o["psnr"] > n["psnr"] for o, n in pairs)
        lines += ["", f"Ours vs no adaptation, per floor plan: lower Chamfer on {better_c}/{len(pairs)}, "
                  f"higher PSNR on {better_p}/{len(pairs)}."]
    return "\n".join(lines) + "\n"


def write_figure(out: Path, units: Sequence[str], config: NavConfig, task: str = "fixed") -> Optional[Path]:
    """One row per floor plan, one panel per map: the true obstacles grey, the estimated blue
    (exploration: the agent's true path in orange, its collisions as red dots); written to
    ``maps.png`` (fixed) or ``explore_maps.png``."""

    names = (REFERENCE,) + tuple(config.methods)
    middle = "/explore/" if task == "explore" else "/"
    unit = lambda seed, name: f"plan{seed}{middle}{name}"  # noqa: E731
    plans = [s for s in config.floorplans if any(unit(s, n) in units for n in names)
             and all(map_path(out, unit(s, n)).exists() for n in names if unit(s, n) in units)]
    if not plans:
        return None
    # matplotlib's object API: no pyplot, so no backend is chosen for the user's session.
    fig = Figure(figsize=(2.6 * len(names), 1.9 * len(plans)))
    axes = fig.subplots(len(plans), len(names), squeeze=False)
    for row, seed in enumerate(plans):
        for col, name in enumerate(names):
            ax = axes[row, col]
            ax.set_axis_off()
            path = map_path(out, unit(seed, name))
            if not path.exists():
                continue
            arrays, meta = io.load_arrays(path)
            estimate, truth, inside = arrays["map"], arrays["truth"], arrays["inside"]
            rgb = np.ones(truth.shape + (3,))
            rgb[~inside] = 0.92
            rgb[estimate == 0.0] = (0.85, 0.92, 1.0)  # known free: pale blue
            rgb[truth] = 0.55  # true obstacles: grey
            rgb[estimate == 1.0] = (0.1, 0.3, 0.9)  # estimated obstacles: blue
            ax.imshow(np.transpose(rgb, (1, 0, 2)), origin="lower", interpolation="nearest")
            if "poses" in arrays:  # cell coordinates of the true path (imshow's pixel centres are integers)
                ij = (arrays["poses"][:, :2] - np.asarray(meta["origin"])) / float(meta["cell"]) - 0.5
                ax.plot(ij[:, 0], ij[:, 1], color=(1.0, 0.55, 0.0), linewidth=0.7)
                hit = np.flatnonzero(arrays["collisions"]) + 1
                ax.plot(ij[hit, 0], ij[hit, 1], "o", color="red", markersize=1.5)
            if row == 0:
                ax.set_title("GT depth" if name == REFERENCE else PAPER_NAMES[name], fontsize=9)
    fig.tight_layout()
    path = out / ("explore_maps.png" if task == "explore" else "maps.png")
    return report.save_figure(fig, path)


# --------------------------------------------------------------------------------------
# Command line.
# --------------------------------------------------------------------------------------


def run(config: NavConfig, out: Path, *, fresh: bool = False, progress: bool = True,
        weights: Optional[Path] = None) -> List[dict]:
    """Run every unfinished unit of ``config`` into ``out``; write the table and figure."""
    out.mkdir(parents=True, exist_ok=True)
    units_path = out / "units.jsonl"
    if fresh and units_path.exists():
        units_path.unlink()
    done = report.read_cells(units_path, repair=True)
    units = plan_units(config)
    expected = {task: config_hash(config, task) for task in TASKS}
    changed = [u for u, rec in done.items() if u in units and rec.get("config_hash") != expected[unit_task(u)]]
    if changed:
        raise SystemExit(f"error: {len(changed)} finished units in {units_path} were made with another config "
                         f"(e.g. {changed[0]}); use another --out or --fresh")
    todo = [u for u in units if u not in done or not map_path(out, u).exists()]
    print(f"preset {config.preset}: {len(units)} units, {len(units) - len(todo)} already done, {len(todo)} to run -> {out}")
    if todo:
        enable_compilation_cache()
        navigator = Navigator(config, out, progress=progress, weights=weights)
        stale = [u for u, rec in done.items() if u in units and rec.get("checkpoint_sha256") != navigator.checkpoint_sha256]
        if stale:
            raise SystemExit(f"error: {len(stale)} finished units in {units_path} were made with another source "
                             f"network (e.g. {stale[0]}); use another --out or --fresh")
        bar = tqdm(todo, desc="units", unit="unit", disable=not progress, dynamic_ncols=True)
        for unit in bar:
            bar.set_postfix_str(unit)
            record, _ = navigator.run_unit(unit)
            io.append_line(units_path, json.dumps(record, sort_keys=True))
            done[unit] = record
        bar.close()
    records = [done[u] for u in units if u in done]
    table = format_table(records, config)
    io.atomic_write_text(out / "table.md", table)
    figures = [f for f in (write_figure(out, units, config, task) for task in config.tasks) if f is not None]
    print(table)
    print(f"wrote {out / 'table.md'}" + "".join(f" and {f}" for f in figures))
    return records


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.navigation", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="default", help=f"{' | '.join(PRESETS)} (default: default)")
    parser.add_argument("--methods", help=f"comma-separated, among {', '.join(NAV_METHODS)} (default: all)")
    parser.add_argument("--floorplans", help="comma-separated floor-plan seeds (default: the preset's)")
    parser.add_argument("--steps", type=int, help="poses per fixed-trajectory episode (default: the preset's)")
    parser.add_argument("--tasks", help=f"comma-separated, among {', '.join(TASKS)} (default: both)")
    parser.add_argument("--explore-steps", type=int, help="poses per exploration episode (default: the preset's)")
    parser.add_argument("--out", help="output folder (default: results/navigation-<preset>)")
    parser.add_argument("--fresh", action="store_true", help="discard finished units in --out and start over")
    parser.add_argument("--weights", type=Path,
                        help="source network checkpoint (.msgpack) instead of the pretraining preset's "
                             "(ensure_source_checkpoint, which retrains when its config changed)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser


def resolve_config(args: argparse.Namespace) -> NavConfig:
    config = get_config(args.preset)
    changes = {}
    if args.methods is not None:
        changes["methods"] = tuple(s.strip() for s in args.methods.split(",") if s.strip())
    if args.floorplans is not None:
        try:
            changes["floorplans"] = tuple(int(s) for s in args.floorplans.split(","))
        except ValueError:
            raise SystemExit(f"error: --floorplans takes comma-separated integers, got {args.floorplans!r}") from None
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.tasks is not None:
        changes["tasks"] = tuple(s.strip() for s in args.tasks.split(",") if s.strip())
    if args.explore_steps is not None:
        changes["explore_steps"] = args.explore_steps
    try:
        return config.replace(**changes)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from None


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    config = resolve_config(args)
    out = Path(args.out) if args.out else REPO_ROOT / "results" / f"navigation-{config.preset}"
    if args.weights is not None and not args.weights.exists():
        raise SystemExit(f"error: --weights {args.weights}: no such file")
    run(config, out, fresh=args.fresh, progress=not args.no_progress, weights=args.weights)
    return 0


if __name__ == "__main__":
    sys.exit(main())
