"""Sweep presets, big_vision style: plain Python returning one nested, frozen config.

``get_config("smoke" | "default" | "paper")``. Every number of an experiment lives here or in
the ``AdaptConfig`` / ``DataConfig`` / ``ModelConfig`` it names, or in a method's own
registry entry (``method_params`` overrides those); the sweep hashes the whole config into
each result row. ``paper`` is the official code's setting; each departure of ``default`` is
one field below with its reason (numbers: docs/decisions.md).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Tuple

from pcal_jax.config import AdaptConfig, field_value, override, stable_identity
from pcal_jax.losses import ChamferNormalOptions
from pcal_jax.methods import METHODS
from pcal_jax.protocols import PROTOCOLS
from pcal_jax.shifts import SHIFTS
from pcal_jax.stretch import SceneSizeRule
from pcal_jax.views import ViewConfig

__all__ = ["SweepConfig", "get_config", "PRESETS", "ONLINE_SHIFTS", "OFFLINE_PROTOCOLS", "Variant", "VARIANTS",
           "PAPER_RECIPE_FIELDS", "COLUMNS"]

# The ten online shifts, in the order of the paper's tables (B.28-B.39).
ONLINE_SHIFTS = (
    "dataset_shift", "low_light", "white_balance", "gamma", "large_scene",
    "small_scene", "rotation", "gaussian_noise", "salt_pepper", "speckle",
)
OFFLINE_PROTOCOLS = ("offline_5pct", "offline_10pct")
# The paper's offline tables use the target data set as is.
OFFLINE_SHIFT = "dataset_shift"

ALL_METHODS = tuple(METHODS)  # the registry's order: the paper's table order

# The AdaptConfig fields where ``default`` departs from the official recipe for accuracy, chosen on
# validation scenes (decisions 1, 4, 5, 9, 11). Its other departures are cost and budget: M query
# points, the network's size, one image per step, and they stay. ``ours_paper`` takes the ``paper``
# preset's value of each of these, so a table shows what the departures buy (issue 17, item 4).
PAPER_RECIPE_FIELDS = ("learning_rate", "views.max_translation", "views.fill_holes", "views.per_loss",
                       "scene_size.low", "scene_size.high", "scene_size.log_depth")


@dataclasses.dataclass(frozen=True)
class Variant:
    """A sweep column that runs the registry method ``base`` under other ``AdaptConfig`` values.

    ``changes``: ``(dotted field, value)`` pairs applied on top of the sweep's config for every
    protocol (after the protocol's N_aug, which no variant changes). A variant has no row in the
    paper's tables, so the comparisons with the paper and the "best other method" ignore it.
    """

    base: str
    changes: Tuple[Tuple[str, Any], ...]
    label: str

    def adapt_config(self, config: AdaptConfig) -> AdaptConfig:
        return override(config, dict(self.changes))


def _paper_recipe() -> Tuple[Tuple[str, Any], ...]:
    """``(field, the paper preset's value)`` for each of ``PAPER_RECIPE_FIELDS``."""
    paper = _paper_adapt()
    return tuple((name, field_value(paper, name)) for name in PAPER_RECIPE_FIELDS)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """One experiment: which data, network, methods, shifts, protocols and seeds."""

    preset: str
    data: str  # a pcal_jax.data DATA_PRESETS name
    model: str  # a pcal_jax.model MODEL_PRESETS name
    adapt: AdaptConfig
    methods: Tuple[str, ...] = ALL_METHODS
    shifts: Tuple[str, ...] = ONLINE_SHIFTS
    protocols: Tuple[str, ...] = ("online",) + OFFLINE_PROTOCOLS
    seeds: Tuple[int, ...] = (0,)  # adaptation seeds: offline splits, source pairs, step keys
    data_seeds: Tuple[int, ...] = (0,)  # which target rooms: 0 = the benchmark's own, d > 0 others
    pretrain_preset: str = "default"  # experiments.pretrain preset, if the checkpoint must be (re)built
    qualitative_methods: Tuple[str, ...] = ("no_adaptation", "ours")
    # N_aug per protocol where it should differ from the protocol's own (paper: 20 / 10 offline);
    # the smoke preset uses one N_aug everywhere so every method compiles once.
    protocol_num_views: Tuple[Tuple[str, int], ...] = ()
    # Method hyper-parameter overrides as ("method.field", value) pairs, e.g.
    # (("mask.drop_fraction", 0.2),); the registry's values otherwise.
    method_params: Tuple[Tuple[str, Any], ...] = ()

    def __post_init__(self):
        for field, valid in (("methods", COLUMNS), ("shifts", SHIFTS), ("protocols", PROTOCOLS),
                             ("qualitative_methods", COLUMNS)):
            names = getattr(self, field)
            unknown = [n for n in names if n not in valid]
            if unknown:
                raise ValueError(f"SweepConfig.{field}: unknown {', '.join(map(repr, unknown))}; valid: {', '.join(valid)}")
            _reject_repeats(field, names)
        for field in ("seeds", "data_seeds"):
            values = getattr(self, field)
            if not values or any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in values):
                raise ValueError(f"SweepConfig.{field} must be non-negative integers, got {values!r}")
            _reject_repeats(field, values)
        if not isinstance(self.adapt, AdaptConfig):
            raise TypeError(f"SweepConfig.adapt must be an AdaptConfig, got {type(self.adapt).__name__}")

    def replace(self, **changes) -> "SweepConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """The config as written to ``config.json`` and hashed (``stable_identity``: fields added
        since, at the value earlier runs had, are left out, so their folders stay valid)."""
        fields = dataclasses.asdict(self)
        fields["adapt"] = stable_identity(fields["adapt"])
        return fields


def _reject_repeats(field: str, items: Tuple) -> None:
    # A repeated name would plan the same cell twice and count it as two seeds.
    repeated = sorted({str(x) for x in items if items.count(x) > 1})
    if repeated:
        raise ValueError(f"SweepConfig.{field} names {', '.join(repeated)} more than once")


def get_config(preset: str = "default") -> SweepConfig:
    """The sweep preset ``preset``; a clear error lists the valid ones."""
    if preset not in PRESETS:
        raise KeyError(f"unknown sweep preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    return PRESETS[preset]()


def _smoke() -> SweepConfig:
    # Everything tiny: a minute end to end, exercised by the tests; the default preset's departures.
    return SweepConfig(
        preset="smoke", data="smoke", model="smoke", pretrain_preset="smoke",
        adapt=AdaptConfig(
            learning_rate=1e-4, batch_size=2,
            views=ViewConfig(num_views=2, fill_holes=True, per_loss=False),
            geometry=ChamferNormalOptions(num_points=128, chunk=128, scale_invariant=True),
        ),
        methods=("no_adaptation", "bn_stats", "flip", "gt_training", "ours"),
        shifts=("dataset_shift", "gamma", "small_scene"),
        protocol_num_views=(("offline_5pct", 2), ("offline_10pct", 2)),
    )


def _default() -> SweepConfig:
    # The paper's protocol on the embedded benchmark at 64x128. Five fields depart from the
    # official config, each chosen on held-out validation scenes (`--validation`, another data
    # seed), never on reported cells (docs/decisions.md has the numbers and commands).
    return SweepConfig(
        preset="default", data="default", model="default", pretrain_preset="default",
        adapt=AdaptConfig(
            # 1e-4 (official 1e-5): chosen on benchmark v3's validation scenes by entry 29's rule
            # (decisions 1, 29, 30: 1e-4 won on v1, 1e-5 on v2, 1e-4 on v3 with metric losses);
            # on v4's the whole recipe beat the official one again (decisions 38).
            learning_rate=1e-4,
            # One image per step (official: 4 samples of the augmented set). A step still holds
            # 1 + N_aug samples; B = 4 images would give N / 4 steps per scene of N images.
            batch_size=1,
            views=ViewConfig(
                num_views=10,
                # 0.75 m per axis (official 0.5): a longer translation anchors the scale harder.
                max_translation=0.75,
                # Holes of the splat filled in the view image (official: left black).
                fill_holes=True,
                # One view serves Chamfer and normal (official: one each; half the view work).
                per_loss=False,
            ),
            geometry=ChamferNormalOptions(
                num_points=1024, chunk=512,
                # Metric Chamfer/normal, the official form (decisions 3, 29: the scale-invariant
                # losses won on the first benchmark, not on this one).
                scale_invariant=False,
            ),
        ),
    )


def _paper() -> SweepConfig:
    # The official code's settings at 256x512 with the full-width network (hours per table on
    # CPU): Eq. 1 on mean log depth (0.1 / 0.9), holes of the splat left black, metric losses.
    # Kept departures, for cost: M = 4096 query points per image instead of every pixel, and
    # the network's activations rematerialised (remat_network: same values, less memory).
    return SweepConfig(preset="paper", data="paper", model="paper", pretrain_preset="paper", adapt=_paper_adapt())


def _paper_adapt() -> AdaptConfig:
    return AdaptConfig(
        learning_rate=1e-5, weight_decay=1e-4, batch_size=4, epochs=1,
        views=ViewConfig(num_views=10, max_translation=0.5, splat_max_depth=20.0, fill_holes=False),
        geometry=ChamferNormalOptions(num_points=4096, num_neighbors=15, max_sq_dist=0.5, chunk=1024,
                                      scale_invariant=False),
        scene_size=SceneSizeRule(low=0.1, high=0.9, sigma=0.8, log_depth=True),
        remat_network=True,
    )


def _report() -> SweepConfig:
    # The default preset on 3 sets of target rooms × 2 adaptation seeds: the tables' intervals
    # then resample 21 target rooms instead of 7 (the large / small splits 15 / 12 instead of 5 / 4;
    # benchmark v3 and v4), seven default sweeps of work (--dry-run).
    # It carries the official-recipe column too (``ours_paper``): 5 min more per default sweep, so
    # the default preset leaves it to ``--methods`` (its 20-minute budget, issue 17).
    return _default().replace(preset="report", data_seeds=(0, 1, 2), seeds=(0, 1), methods=COLUMNS)


PRESETS = {"smoke": _smoke, "default": _default, "paper": _paper, "report": _report}

VARIANTS = {"ours_paper": Variant("ours", _paper_recipe(), "Ours (official recipe)")}
COLUMNS = ALL_METHODS + tuple(VARIANTS)  # what a sweep's ``methods`` may name
