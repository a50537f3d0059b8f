"""Real data sets (Stanford 2D-3D-S, OmniScenes): ``load_real_dataset`` picks the layout by name.

    from pcal_jax.data.real import load_real_dataset
    splits = load_real_dataset("omniscenes", "data/", height=256, width=512)  # target, large, small

The modules depend one way: ``real_common`` (projection, file reading, cache, splits) <-
``stanford`` / ``omniscenes`` (each layout's names and poses) <- this module, which knows both
layouts. It re-exports ``real_common``'s names, so ``pcal_jax.data.real`` is the one import
for the real data (how the ground truth is made: ``pcal_jax.data.real_common``).
"""

from __future__ import annotations

import os
from typing import Dict, Mapping, Optional, Sequence

from pcal_jax.data import real_common
from pcal_jax.data.omniscenes import load_omniscenes
from pcal_jax.data.real_common import (
    CACHE_VERSION,
    OFFICIAL_TO_OURS,
    REAL_SPLIT_NAMES,
    ROOM_CATEGORIES,
    TRACES,
    Frame,
    RealDataError,
    build_real_splits,
    cache_path,
    camera_points,
    frame_depth,
    in_box,
    load_frames,
    project_depth,
    quantile_box,
    read_image,
    read_point_cloud,
    resize_image,
    room_category,
)
from pcal_jax.data.splits import Split
from pcal_jax.data.stanford import load_stanford

__all__ = ["REAL_DATASETS", "load_real_dataset", "load_stanford", "load_omniscenes", "TRACES",
           *real_common.__all__]

REAL_DATASETS = ("stanford", "omniscenes")


def load_real_dataset(
    name: str,
    root: str | os.PathLike,
    *,
    height: int,
    width: int,
    split: Optional[str] = None,
    progress: bool = True,
    cache_dir: Optional[str | os.PathLike] = None,
    quantile: float = 0.05,
    resize: str = "linear",
    categories: Optional[Mapping[str, Sequence[str]]] = None,
) -> Dict[str, Split]:
    """Load Stanford 2D-3D-S or OmniScenes as the sweep's ``{"target", "large", "small"}`` splits.

    Args:
      name: ``"stanford"`` or ``"omniscenes"``.
      root: the folder holding ``stanford/`` / ``omniscenes/`` (the official code's ``data/``),
        or the data set's own folder.
      height, width: working resolution (width = 2 height), e.g. 256 × 512 as the paper.
      split: OmniScenes capture split, the ``{split}_pano`` folder (default ``"turtlebot"``,
        the paper's); Stanford: one area folder such as ``"area_3"`` (default: every area).
      progress: show a progress bar.
      cache_dir: where per-image caches go (default ``<data cache>/real``).
      quantile: the out-of-room filter's quantile (official 0.05).
      resize: ``"linear"`` (official, OpenCV bilinear) or ``"area"``.
      categories: ``{"large": prefixes, "small": prefixes}``; default ``ROOM_CATEGORIES[name]``.

    Returns:
      ``{"target": Split, "large": Split, "small": Split}``; ``scene_ids`` = one id per room.
    """
    if name not in REAL_DATASETS:
        raise ValueError(f"unknown real data set {name!r}; expected one of {REAL_DATASETS}")
    options = dict(height=height, width=width, progress=progress, cache_dir=cache_dir, quantile=quantile,
                   resize=resize, categories=categories)
    if name == "stanford":
        return load_stanford(root, area=split, **options)
    return load_omniscenes(root, split="turtlebot" if split is None else split, **options)
