"""The bench's view of the adaptation API: a flat set of the config fields its studies vary.

The studies read the nested ``AdaptConfig`` through ``knobs`` (the few fields they report)
and change it through ``with_knobs`` (the same flat names, mapped to their dotted fields), so a
study's table and its ``--set``-style overrides use one vocabulary. Everything else is the
library's own API, re-exported under the names the studies use.
"""

from __future__ import annotations

from typing import Any, Dict, List, NamedTuple

import jax
import numpy as np

from experiments.configs import get_config
from pcal_jax import adapt, losses, methods, stretch, views
from pcal_jax.config import field_value, override
from pcal_jax.knn import knn  # noqa: F401  (re-exported for the studies)

METHODS = methods.METHODS
get_method = methods.get_method
make_adapter = adapt.make_adapter

# Flat knob -> dotted AdaptConfig field (or a method's hyper-parameter, "method.field").
KNOB_FIELDS = {
    "batch_size": "batch_size",
    "num_views": "views.num_views",
    "num_points": "geometry.num_points",
    "num_neighbors": "geometry.num_neighbors",
    "knn_chunk": "geometry.chunk",
    "max_sq_dist": "geometry.max_sq_dist",
    "max_translation": "views.max_translation",
    "views_per_loss": "views.per_loss",
    "learning_rate": "learning_rate",
    "network_dtype": "network_dtype",
}


class Knobs(NamedTuple):
    """The adaptation-config fields the bench reads."""

    batch_size: int
    num_views: int
    num_points: int
    num_neighbors: int
    knn_chunk: int
    max_sq_dist: float
    max_translation: float
    views_per_loss: bool
    pseudo_label_rotations: int
    learning_rate: float
    network_dtype: str


def preset_config(name: str):
    """The adaptation config of the sweep preset ``name`` (``experiments.configs``)."""
    return get_config(name).adapt


def knobs(config) -> Knobs:
    values = {name: field_value(config, dotted) for name, dotted in KNOB_FIELDS.items()}
    return Knobs(**values, pseudo_label_rotations=methods.METHODS["pseudo_label"].params.num_rotations)


def with_knobs(config, **changes):
    """``config`` with flat ``Knobs`` fields changed (mapped to their dotted names)."""
    unknown = sorted(set(changes) - set(KNOB_FIELDS))
    if unknown:
        raise KeyError(f"unknown bench knobs {unknown}; valid: {', '.join(KNOB_FIELDS)}")
    return override(config, {KNOB_FIELDS[name]: value for name, value in changes.items()}) if changes else config


def step_compiler_options(*, memory_optimized: bool = False) -> Dict[str, Any]:
    """The XLA options the project compiles steps with; ``memory_optimized`` adds the
    memory-minimising scheduler."""
    return adapt.step_compiler_options(adapt.MEMORY_OPTIMIZED_SCHEDULER if memory_optimized else None)


def state_params(state):
    """The adapted parameters of a step's state."""
    return state.params


def first_moments(state) -> List[np.ndarray]:
    """Adam's first moments of a step's state, float64 (after one step: (1 − β₁) · gradient)."""
    return [np.asarray(x, np.float64) for path, x in jax.tree_util.tree_leaves_with_path(state.opt_state)
            if ".mu" in jax.tree_util.keystr(path)]


def make_views(key, image, depth, config, *, rigid: bool = False):
    """One image's synthetic views (``views.make_views``); ``rigid``: pose warps only."""
    return views.make_views(key, image, depth, config.views, None if rigid else config.scene_size)


def scene_size(depth, config):
    """(small, large) booleans of a predicted range map: the stretch branch's decision."""
    return stretch.scene_size(depth, config.scene_size)


def chamfer_normal(key, depth, view_depth, view_valid, rotation, translation, *, num_points: int,
                   num_neighbors: int, max_sq_dist: float, chunk: int):
    """The M-point Chamfer and normal losses of one view: ``(chamfer (), normal ())``."""
    options = losses.ChamferNormalOptions(num_points=num_points, num_neighbors=num_neighbors,
                                          max_sq_dist=max_sq_dist, chunk=chunk)
    return tuple(losses.chamfer_normal_loss(key, depth, view_depth, view_valid, rotation, translation, options=options))
