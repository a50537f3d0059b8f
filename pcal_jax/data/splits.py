"""The embedded benchmark's splits: configs, presets, building and the on-disk cache.

Five splits, each a :class:`Split` of panoramas grouped by scene:

=============  =========================================  ==========================
split          scenes                                      role (paper)
=============  =========================================  ==========================
source_train   source style, mostly medium (some small)   Matterport3D (pretraining)
source_val     same distribution, other seeds             Matterport3D validation
target         medium rooms, target style                  Stanford 2D-3D-S / OmniScenes
large          large halls, target style                   their large scenes
small          small rooms, target style                   their small scenes
=============  =========================================  ==========================

``large`` and ``small`` are drawn in the target style, like the paper's large/small scene
subsets of the target data sets: the shift is size *on top of* the dataset shift.

Every scene and camera seed is derived from ``(config.seed, split, scene index)`` with
``np.random.SeedSequence``, so splits never share a scene and a split does not change when
another split's count changes. Images are quantised to uint8 at build time, as a camera
delivers them (and as the official code reads JPEG/PNG files); ``Split.images`` holds
``q / 255`` as float32.

Cache: one ``save_arrays`` archive per split in ``<cache_dir>/<split>-<key>.npz``, key =
``config_hash`` of the config and ``DATA_VERSION``; written atomically, verified by its
checksum and metadata when loaded, rebuilt when missing, corrupt or stale.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import Dict, Mapping, Tuple

import numpy as np
from tqdm.auto import tqdm

from pcal_jax import io
from pcal_jax.data.render import render_panorama, sample_camera_positions
from pcal_jax.data.scenes import make_scene

__all__ = [
    "DATA_VERSION",
    "SPLIT_NAMES",
    "DataConfig",
    "DATA_PRESETS",
    "Split",
    "split_plan",
    "build_split",
    "load_split",
    "load_splits",
    "default_cache_dir",
    "split_cache_path",
]

# Bump whenever scene generation, rendering or the cache layout changes: it is part of
# the cache key, so old caches are never mistaken for current ones.
DATA_VERSION = 1

SPLIT_NAMES = ("source_train", "source_val", "target", "large", "small")
_SPLIT_CODES = {name: i for i, name in enumerate(SPLIT_NAMES)}  # stable seed-derivation codes


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Everything that determines the benchmark's data (and so its cache key).

    Attributes:
      height, width: panorama size.
      seed: master seed.
      source_train_scenes, source_val_scenes, target_scenes, large_scenes, small_scenes:
        scenes per split.
      views_per_scene: panoramas per source scene.
      target_views_per_scene: panoramas per scene of target / large / small.
      source_small_fraction: fraction of source scenes that are small rooms (rest medium).
      source_style, target_style: scene styles (names in ``scenes.STYLES``).
      supersample: colour rays per pixel per axis (box filter against texture aliasing).
    """

    height: int = 64
    width: int = 128
    seed: int = 0
    source_train_scenes: int = 200
    source_val_scenes: int = 20
    target_scenes: int = 6
    large_scenes: int = 5
    small_scenes: int = 5
    views_per_scene: int = 5
    target_views_per_scene: int = 6
    source_small_fraction: float = 0.1
    source_style: str = "source"
    target_style: str = "target"
    supersample: int = 2

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                    raise TypeError(f"DataConfig.{field.name} must be an int, got {value!r}")
        if self.height < 2 or self.width < 2 or self.width != 2 * self.height:
            raise ValueError(f"DataConfig needs an equirectangular size with width = 2 height, got {self.height}x{self.width}")
        for name in ("source_train_scenes", "source_val_scenes", "target_scenes", "large_scenes", "small_scenes"):
            if getattr(self, name) < 1:
                raise ValueError(f"DataConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.views_per_scene < 1 or self.target_views_per_scene < 1 or self.supersample < 1:
            raise ValueError("DataConfig views per scene and supersample must be >= 1")
        if not 0.0 <= self.source_small_fraction <= 1.0:
            raise ValueError(f"DataConfig.source_small_fraction must be in [0, 1], got {self.source_small_fraction}")

    def scenes(self, split: str) -> int:
        """Number of scenes in ``split``."""
        return getattr(self, f"{_check_split(split)}_scenes")

    def views(self, split: str) -> int:
        """Panoramas per scene in ``split``."""
        return self.views_per_scene if _check_split(split).startswith("source") else self.target_views_per_scene


DATA_PRESETS: Mapping[str, DataConfig] = {
    # Builds in seconds: tests and quick checks.
    "smoke": DataConfig(height=32, width=64, source_train_scenes=6, source_val_scenes=2, target_scenes=2,
                        large_scenes=2, small_scenes=2, views_per_scene=3, target_views_per_scene=3),
    # The sweep's default: ≈ 1000 source panoramas, 100 validation, ≈ 30–36 per target split.
    "default": DataConfig(),
    # Paper resolution (256 × 512), more of everything. One colour ray per pixel: at this
    # resolution textures are not aliased much, and it renders ≈ 4× faster.
    "paper": DataConfig(height=256, width=512, source_train_scenes=400, source_val_scenes=50, target_scenes=10,
                        large_scenes=8, small_scenes=8, views_per_scene=5, target_views_per_scene=8, supersample=1),
}


def _check_split(split: str) -> str:
    if split not in _SPLIT_CODES:
        raise ValueError(f"unknown split {split!r}; expected one of {SPLIT_NAMES}")
    return split


@dataclasses.dataclass(frozen=True, eq=False)
class Split:
    """N panoramas of one split (NumPy arrays).

    Attributes:
      name: split name (or ``"<split>:<shift>"`` for a shifted copy).
      images: (N, H, W, 3) float32 in [0, 1].
      depths: (N, H, W) float32 range in metres, 0 = invalid.
      scene_ids: (N,) int32; panoramas of one scene share an id (protocols adapt per scene).
      positions: (N, 3) float32 camera centres in their scene's world frame.
    """

    name: str
    images: np.ndarray
    depths: np.ndarray
    scene_ids: np.ndarray
    positions: np.ndarray

    def __post_init__(self):
        n = len(self.images)
        if self.images.ndim != 4 or self.images.shape[-1] != 3:
            raise ValueError(f"Split.images must be (N, H, W, 3), got {self.images.shape}")
        if self.depths.shape != self.images.shape[:3]:
            raise ValueError(f"Split.depths must be (N, H, W) = {self.images.shape[:3]}, got {self.depths.shape}")
        if self.scene_ids.shape != (n,) or self.positions.shape != (n, 3):
            raise ValueError(
                f"Split.scene_ids must be ({n},) and positions ({n}, 3), got {self.scene_ids.shape}, {self.positions.shape}"
            )
        for field, dtype in (("images", np.float32), ("depths", np.float32), ("scene_ids", np.int32), ("positions", np.float32)):
            if getattr(self, field).dtype != dtype:
                raise TypeError(f"Split.{field} must be {np.dtype(dtype).name}, got {getattr(self, field).dtype}")

    def __len__(self) -> int:
        return len(self.images)

    def replace(self, **changes) -> "Split":
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def subset(self, indices) -> "Split":
        """The panoramas at ``indices`` (array of ints or a boolean mask), in that order."""
        indices = np.asarray(indices)
        return self.replace(images=self.images[indices], depths=self.depths[indices],
                            scene_ids=self.scene_ids[indices], positions=self.positions[indices])

    def scenes(self) -> np.ndarray:
        """Distinct scene ids in order of first appearance."""
        ids = self.scene_ids
        _, first = np.unique(ids, return_index=True)
        return ids[np.sort(first)]


# --------------------------------------------------------------------------- plan + build


def _derived_seed(config: DataConfig, split: str, index: int, purpose: int) -> int:
    """A 32-bit seed for (split, scene index, purpose 0 = scene / 1 = cameras / 2 = size)."""
    state = np.random.SeedSequence([config.seed, _SPLIT_CODES[split], index, purpose]).generate_state(1)
    return int(state[0])


def split_plan(config: DataConfig, split: str) -> list[Tuple[int, str, str]]:
    """``[(scene_seed, size, style), ...]`` of the scenes of ``split``, in order."""
    _check_split(split)
    plan = []
    for i in range(config.scenes(split)):
        seed = _derived_seed(config, split, i, 0)
        if split.startswith("source"):
            size_rng = np.random.default_rng(_derived_seed(config, split, i, 2))
            size = "small" if size_rng.random() < config.source_small_fraction else "medium"
            plan.append((seed, size, config.source_style))
        elif split == "target":
            plan.append((seed, "medium", config.target_style))
        else:
            plan.append((seed, split, config.target_style))  # "large" / "small"
    return plan


def build_split(config: DataConfig, split: str, *, progress: bool = True) -> Split:
    """Render ``split`` from scratch (no cache) -> :class:`Split`; deterministic given the config."""
    plan = split_plan(config, split)
    views = config.views(split)
    n = len(plan) * views
    h, w = config.height, config.width
    images = np.zeros((n, h, w, 3), dtype=np.uint8)
    depths = np.zeros((n, h, w), dtype=np.float32)
    scene_ids = np.zeros(n, dtype=np.int32)
    positions = np.zeros((n, 3), dtype=np.float32)
    bar = tqdm(total=n, desc=f"rendering {split} ({h}x{w})", unit="pano", disable=not progress, leave=False)
    k = 0
    for i, (seed, size, style) in enumerate(plan):
        scene = make_scene(seed, size=size, style=style)
        cams = sample_camera_positions(scene, views, seed=_derived_seed(config, split, i, 1))
        for position in cams:
            rgb, depth = render_panorama(scene, position, height=h, width=w, supersample=config.supersample)
            images[k] = _quantise(rgb)
            depths[k] = depth
            scene_ids[k] = i
            positions[k] = position
            k += 1
            bar.update(1)
    bar.close()
    return Split(name=split, images=images.astype(np.float32) / np.float32(255.0), depths=depths,
                 scene_ids=scene_ids, positions=positions)


def _quantise(rgb: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] -> uint8 with round-to-nearest, as a camera's 8-bit output."""
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


# --------------------------------------------------------------------------- cache


def default_cache_dir() -> Path:
    """``$PCAL_CACHE`` if set, else ``<repo>/.cache/data``."""
    env = os.environ.get("PCAL_CACHE")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / ".cache" / "data"


def _cache_key(config: DataConfig) -> str:
    return io.config_hash({"config": dataclasses.asdict(config), "version": DATA_VERSION})


def split_cache_path(config: DataConfig, split: str, *, cache_dir=None) -> Path:
    """Where ``split`` of ``config`` is cached."""
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return directory / f"{_check_split(split)}-{_cache_key(config)}.npz"


def _metadata(config: DataConfig, split: str) -> dict:
    return {"config": dataclasses.asdict(config), "version": DATA_VERSION, "split": split}


def load_split(config: DataConfig, split: str, *, cache_dir=None, progress: bool = True) -> Tuple[Split, bool]:
    """Load ``split`` from the cache, or build and cache it.

    Returns:
      ``(split, built)``: ``built`` is True when it was rendered now (no cache file, or the
      file was corrupt / partial / stale and has been replaced), False when loaded.
    """
    path = split_cache_path(config, split, cache_dir=cache_dir)
    expected = _metadata(config, split)
    try:
        arrays, metadata = io.load_arrays(path)
        if metadata != expected:
            raise io.CorruptFileError(f"{path} holds other data ({metadata.get('split')}, version {metadata.get('version')})")
        loaded = _from_arrays(split, arrays, config)
        return loaded, False
    except FileNotFoundError:
        pass
    except (io.CorruptFileError, KeyError, ValueError, TypeError) as error:
        # Never use a damaged file: say so and rebuild it.
        warnings.warn(f"rebuilding data cache {path.name}: {error}", RuntimeWarning, stacklevel=2)
    fresh = build_split(config, split, progress=progress)
    io.save_arrays(path, _to_arrays(fresh), metadata=expected)
    return fresh, True


def _to_arrays(split: Split) -> dict:
    return {
        "images": _quantise(split.images),  # exact: images are already q / 255
        "depths": split.depths,
        "scene_ids": split.scene_ids,
        "positions": split.positions,
    }


def _from_arrays(name: str, arrays: Mapping[str, np.ndarray], config: DataConfig) -> Split:
    images = arrays["images"]
    n = config.scenes(name) * config.views(name)
    if images.dtype != np.uint8 or images.shape != (n, config.height, config.width, 3):
        raise io.CorruptFileError(f"cached {name} images have {images.dtype} {images.shape}, expected uint8 {(n, config.height, config.width, 3)}")
    return Split(name=name, images=images.astype(np.float32) / np.float32(255.0), depths=arrays["depths"],
                 scene_ids=arrays["scene_ids"], positions=arrays["positions"])


def load_splits(config: DataConfig | str = "default", *, cache_dir=None, progress: bool = True,
                splits: Tuple[str, ...] = SPLIT_NAMES) -> Dict[str, Split]:
    """All splits of ``config`` (a DataConfig or a preset name), from the cache or built.

    Returns:
      ``{"source_train": Split, "source_val": ..., "target": ..., "large": ..., "small": ...}``
      (or only the requested ``splits``).
    """
    if isinstance(config, str):
        if config not in DATA_PRESETS:
            raise ValueError(f"unknown data preset {config!r}; expected one of {sorted(DATA_PRESETS)}")
        config = DATA_PRESETS[config]
    if not isinstance(config, DataConfig):
        raise TypeError(f"load_splits needs a DataConfig or a preset name, got {type(config).__name__}")
    return {name: load_split(config, name, cache_dir=cache_dir, progress=progress)[0] for name in splits}
