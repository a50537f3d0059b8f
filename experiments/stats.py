"""Uncertainty of the sweep's comparisons: a paired bootstrap over rooms (pure numpy, seeded).

A method adapts per room (scene), so rooms are the independent units of a comparison. For
two methods evaluated on the same rooms, ``paired_bootstrap(a, b)`` resamples rooms with
replacement and returns the mean of ``a − b`` over rooms with its percentile interval; a
difference is *significant* when the interval excludes zero.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

__all__ = ["Interval", "paired_bootstrap", "room_means"]


class Interval(NamedTuple):
    """mean difference and its (low, high) interval; ``significant``: the interval excludes 0."""

    mean: float
    low: float
    high: float

    @property
    def significant(self) -> bool:
        return self.low > 0 or self.high < 0


def paired_bootstrap(a: Sequence[float], b: Sequence[float], *, level: float = 0.95, num_resamples: int = 4000,
                     seed: int = 0) -> Interval:
    """Mean over rooms of ``a − b`` (R,) and its ``level`` percentile bootstrap interval.

    Rooms are resampled with replacement, the same rooms for both methods (paired), with a
    fixed ``seed``: the same inputs always give the same interval.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 1 or a.shape != b.shape or len(a) == 0:
        raise ValueError(f"paired_bootstrap needs two (R,) arrays of the same rooms, got {a.shape} and {b.shape}")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    diff = a - b
    picks = np.random.default_rng(seed).integers(0, len(diff), size=(num_resamples, len(diff)))
    means = diff[picks].mean(axis=1)
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return Interval(float(diff.mean()), float(low), float(high))


def room_means(records: Sequence[Mapping]) -> dict:
    """Per-room MAE averaged over a cell's seeds: ``{room: MAE}`` from the records' ``scene_mae``.

    Returns {} when a record carries no per-room values (results of an older sweep).
    """
    per_room: dict = {}
    for record in records:
        if "scene_mae" not in record:
            return {}
        for room, value in record["scene_mae"].items():
            per_room.setdefault(room, []).append(value)
    return {room: float(np.mean(values)) for room, values in sorted(per_room.items())}
