"""Uncertainty of the sweep's comparisons: a paired bootstrap over rooms (pure numpy, seeded).

A method adapts per room (scene), so rooms are the independent units of a comparison. For
two methods evaluated on the same rooms, ``paired_bootstrap(a, b)`` resamples rooms with
replacement and returns the mean of ``a − b`` over rooms with its percentile interval; a
difference is *significant* when the interval excludes zero.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

__all__ = ["Interval", "paired_bootstrap", "percentile_interval", "resample_counts", "resampled_means", "room_means",
           "room_weights"]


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
    low, high = percentile_interval(diff[picks].mean(axis=1), level)
    return Interval(float(diff.mean()), low, high)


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


def room_weights(records: Sequence[Mapping]) -> dict:
    """Per-room evaluated images ``{room: n}`` from the records' ``scene_images`` (the same in every
    seed of a cell), or {} when a record carries none (results of an older sweep)."""
    if not records or any("scene_images" not in r for r in records):
        return {}
    return {room: int(n) for room, n in sorted(records[0]["scene_images"].items())}


def resample_counts(num_rooms: int, num_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(num_resamples, num_rooms) int: how often each room is drawn in each bootstrap resample
    (rooms drawn with replacement, ``num_rooms`` draws per resample)."""
    picks = rng.integers(0, num_rooms, size=(num_resamples, num_rooms))
    counts = np.zeros((num_resamples, num_rooms), np.int64)
    np.add.at(counts, (np.arange(num_resamples)[:, None], picks), 1)
    return counts


def percentile_interval(values: Sequence[float], level: float = 0.95) -> tuple:
    """(low, high) percentile interval of a bootstrap distribution, NaNs (undefined resamples) dropped;
    (nan, nan) when none is defined."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if not len(values):
        return float("nan"), float("nan")
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(values, [tail, 100 - tail])
    return float(low), float(high)


def resampled_means(per_room: Mapping[str, float], rooms: Sequence[str], weights: np.ndarray,
                    counts: np.ndarray) -> np.ndarray:
    """(R,) a method's pooled MAE in each bootstrap resample: the mean of ``per_room[room]`` over
    ``rooms`` (n,), weighted by each room's draws ``counts`` (R, n) times its ``weights`` (n,),
    its images. A room absent from ``per_room`` weighs nothing; NaN where nothing drawn is present."""
    present = np.asarray([room in per_room for room in rooms], np.float64)
    mae = np.asarray([per_room.get(room, 0.0) for room in rooms], np.float64)
    drawn = np.asarray(counts, np.float64) * (np.asarray(weights, np.float64) * present)
    total = drawn.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, drawn @ mae / np.where(total > 0, total, 1.0), np.nan)
