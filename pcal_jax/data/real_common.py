"""Real data sets (Stanford 2D-3D-S, OmniScenes): the pieces both layouts share.

``pcal_jax.data.stanford`` and ``pcal_jax.data.omniscenes`` read their layout's file names
and poses into :class:`Frame` records and import this module; ``pcal_jax.data.real`` picks
the layout by name (``load_real_dataset``) and re-exports what is here. Nothing here
imports either layout.

The official code (``dataset.py`` / ``data_utils.py`` / ``utils.py`` of the paper's
repository) makes ground-truth depth by projecting each room's point cloud into the
panorama. This module does the same in our conventions, in these steps:

1. **Camera frame.** A pose file gives a camera centre ``t`` (3,) and a rotation ``R``
   (3, 3) in the point cloud's frame; the official camera-frame points are
   ``(xyz − t) Rᵀ``, in the *official* camera frame: the panorama's centre column looks
   along +x, moving right in the image turns toward −y, z is up (``utils.cloud2idx``:
   image x ∝ 1 − (atan2(y, x) + π) / 2π, image y ∝ atan2(‖(x, y)‖, z) / π).
2. **To our frame** (DESIGN.md §2: centre column +y, right toward +x, z up), in this one
   place, :data:`OFFICIAL_TO_OURS`: ``ours = (−y, x, z)`` of the official point, a turn of
   +90° about z. Every loader goes through :func:`camera_points`.
3. **Z-buffer** (:func:`project_depth`): each point goes to the pixel whose centre is
   nearest to its direction (``sphere.points_to_pixels``, x wraps, y clamps) and the
   *nearest* point wins (the official code projects farther points first so that nearer
   ones overwrite them); pixels no point reaches stay 0 (invalid).
4. **Out-of-room filter** (:func:`quantile_box`, ``utils.out_of_room``): an image whose
   camera centre is not strictly inside the 5 %–95 % quantile box of its room's cloud,
   on all three axes, is skipped.
5. **Images** are read as the camera stored them (8-bit), resized to the working size with
   OpenCV-style bilinear interpolation (``cv2.resize``'s default, what the official loader
   does) or an area filter, and held as ``q / 255`` float32 like the embedded benchmark.
6. **Cache** (:func:`cache_path`): one ``pcal_jax.io`` archive per image and working
   resolution with the resized image, the projected depth and the in-room decision,
   written atomically and keyed by the size, the filter, the pose file's hash and the
   cloud's and image's size and modification time; a stale or corrupt entry is rebuilt.
   A fully cached data set loads without parsing a single point cloud.

:func:`load_frames` (behind ``load_real_dataset``) returns the splits ``"target"`` (every kept image),
``"large"`` and ``"small"`` (the room categories of supplementary §B.1.1, see
:data:`ROOM_CATEGORIES`) with one scene id per room, consistent across the three splits,
so the sweep's protocols run on them as on the embedded benchmark.

Departures from the official code (deliberate, documented):

* Pixel assignment uses our pixel-centre convention (nearest centre), where the official
  code scales normalised coordinates by ``W − 1`` and truncates, which shifts its ground
  truth by up to one pixel against the image (0 px at the left edge, ≈ 1 px at the right).
* Ties in the z-buffer are resolved deterministically (minimum range), where PyTorch's
  ``index_put_`` with repeated indices leaves the winner unspecified.
* The official OmniScenes code finds the pose by replacing every ``"pano"`` in the *full
  path*; we replace only the ``{split}_pano`` folder, so a data root whose path contains
  "pano" still works.
"""

from __future__ import annotations

import collections
import os
import re
import warnings
from pathlib import Path
from typing import Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, UnidentifiedImageError
from tqdm.auto import tqdm

from pcal_jax import io, sphere, validate
from pcal_jax.data.splits import Split, default_cache_dir

__all__ = [
    "REAL_SPLIT_NAMES",
    "ROOM_CATEGORIES",
    "OFFICIAL_TO_OURS",
    "CACHE_VERSION",
    "RealDataError",
    "Frame",
    "camera_points",
    "project_depth",
    "quantile_box",
    "in_box",
    "read_point_cloud",
    "read_image",
    "resize_image",
    "room_category",
    "cache_path",
    "frame_depth",
    "build_real_splits",
    "load_frames",
]

REAL_SPLIT_NAMES = ("target", "large", "small")

# Bump when the projection, the filter or the cache layout changes (part of every entry's key).
CACHE_VERSION = 1

# Supplementary §B.1.1. Matched as prefixes of the room type with case, "_" and "-" ignored
# (see room_category), so that the paper's names ("storage_room", "bride_room") select the
# data sets' spellings ("storage" / "storageRoom", "brideRoom").
ROOM_CATEGORIES: Mapping[str, Mapping[str, Tuple[str, ...]]] = {
    "omniscenes": {"large": ("wedding", "lounge", "lobby"), "small": ("bride", "makeup", "pyebaek")},
    "stanford": {"large": ("hallway", "auditorium"), "small": ("pantry", "wc", "storage", "copy")},
}

# The official camera frame -> ours: the official centre-column axis +x becomes our +y, the
# official right-hand direction −y becomes our +x, z stays up. ours = OFFICIAL_TO_OURS @ official.
OFFICIAL_TO_OURS = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
OFFICIAL_TO_OURS.setflags(write=False)


class RealDataError(ValueError):
    """A real data set's file exists but has the wrong layout or content (the message names it)."""


class Frame(NamedTuple):
    """One panorama of a real data set and what its ground truth is made from.

    Attributes:
      image: the panorama file.
      pose: the pose file it was read from.
      cloud: the room's point-cloud file.
      room: a key unique to the room in the data set (``"area_1/hallway_1"``, ``"pyebaekRoom_1"``).
      room_type: the room's type as spelled in the file names (``"hallway"``, ``"pyebaekRoom"``).
      translation: (3,) float64 camera centre in the cloud's frame.
      rotation: (3, 3) float64 official rotation: official camera-frame points ``R (x − t)``.
    """

    image: Path
    pose: Path
    cloud: Path
    room: str
    room_type: str
    translation: np.ndarray
    rotation: np.ndarray

    @classmethod
    def checked(cls, image: Path, pose: Path, cloud: Path, *, room: str, room_type: str, read_pose) -> "Frame":
        """A frame whose pose and cloud files exist (else an error naming the missing file), the
        pose read with ``read_pose(path) -> (translation, rotation)``."""
        if not pose.is_file():
            raise FileNotFoundError(f"missing pose file {pose} for panorama {image}")
        if not cloud.is_file():
            raise FileNotFoundError(f"missing point cloud {cloud} for panorama {image}")
        translation, rotation = read_pose(pose)
        return cls(image=image, pose=pose, cloud=cloud, room=room, room_type=room_type,
                   translation=translation, rotation=rotation)


# --------------------------------------------------------------------------- geometry


def _check_finite(where: str, name: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{where}: {name} must be finite, got {int(bad.sum())} NaN/inf of {values.size} values "
                         f"(first at index {first})")


def camera_points(xyz: np.ndarray, translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """World points (N, 3) -> our camera frame (N, 3) float64: ``OFFICIAL_TO_OURS · R (x − t)``.

    ``(xyz − t) Rᵀ`` is the official camera frame (``dataset.read_stanford`` /
    ``read_omniscenes``); the subtraction is done in float64 because real clouds sit far from
    their frame's origin (Stanford areas span tens of metres).

    Checked: the shapes (xyz (N, 3), translation (3,), rotation (3, 3)); every value finite.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"camera_points expects points (N, 3), got shape {xyz.shape}")
    translation = np.asarray(translation, dtype=np.float64)
    if translation.shape != (3,):
        raise ValueError(f"camera_points expects a (3,) translation, got shape {translation.shape}")
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3):
        raise ValueError(f"camera_points expects a (3, 3) rotation, got shape {rotation.shape}")
    for name, values in (("xyz", xyz), ("translation", translation), ("rotation", rotation)):
        _check_finite("camera_points", name, values)
    return (xyz - translation) @ (OFFICIAL_TO_OURS @ rotation).T


# Trace counter of the jitted z-buffer pass (tests assert that it compiles once per size).
TRACES: collections.Counter = collections.Counter()


def _zbuffer_chunk_impl(flat: jax.Array, points: jax.Array, count: jax.Array, height: int, width: int) -> jax.Array:
    """Fold the first ``count`` points (C, 3) of a padded chunk into a flat z-buffer (H*W,) by min range."""
    TRACES["zbuffer"] += 1
    xy, distance = sphere.points_to_pixels(points, height, width)
    # Nearest pixel centre: centres sit on integers; x wraps (x = W − 0.5 is column 0), y clamps.
    column = jnp.mod(jnp.floor(xy[:, 0] + 0.5).astype(jnp.int32), width)
    row = jnp.clip(jnp.floor(xy[:, 1] + 0.5).astype(jnp.int32), 0, height - 1)
    valid = (jnp.arange(points.shape[0]) < count) & (distance > 0)
    distance = jnp.where(valid, distance, jnp.inf)
    return flat.at[row * width + column].min(distance)


_zbuffer_chunk = jax.jit(_zbuffer_chunk_impl, static_argnames=("height", "width"))


def project_depth(points: np.ndarray, *, height: int, width: int, chunk_size: int = 1 << 17) -> np.ndarray:
    """Z-buffer a camera-frame point cloud into a range panorama.

    Args:
      points: (N, 3) points in our camera frame (DESIGN.md §2), e.g. from :func:`camera_points`.
      height, width: panorama size.
      chunk_size: points per jitted pass; clouds are padded to whole chunks so one compiled
        pass (per size) serves every cloud, and memory stays bounded for clouds of millions.

    Returns:
      (H, W) float32 range in metres of the nearest point whose direction falls in each
      pixel (nearest pixel centre), 0 where no point falls.

    Checked: points (N, 3) and finite; height, width, chunk_size positive integers.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"project_depth expects points (N, 3), got shape {points.shape}")
    for name, value in (("height", height), ("width", width), ("chunk_size", chunk_size)):
        validate.number(f"project_depth: {name}", value, integer=True, positive=True)
    _check_finite("project_depth", "points", np.asarray(points, dtype=np.float64))
    flat = jnp.full((height * width,), jnp.inf, dtype=jnp.float32)
    for start in range(0, len(points), chunk_size):
        chunk = points[start : start + chunk_size].astype(np.float32)
        padded = np.zeros((chunk_size, 3), dtype=np.float32)
        padded[: len(chunk)] = chunk
        flat = _zbuffer_chunk(flat, padded, np.int32(len(chunk)), height, width)
    depth = np.asarray(flat).reshape(height, width)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def quantile_box(xyz: np.ndarray, *, quantile: float = 0.05) -> Tuple[np.ndarray, np.ndarray]:
    """Per-axis ``quantile`` and ``1 − quantile`` order statistics of a cloud (N, 3) -> (lo (3,), hi (3,)).

    As ``utils.quantile``: the values at sorted positions ``int(N q)`` and ``int(N (1 − q))``
    (clamped to N − 1), not interpolated quantiles.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise ValueError(f"quantile_box expects a non-empty (N, 3) cloud, got shape {xyz.shape}")
    validate.number("quantile_box: quantile", quantile, low=0, high=0.5, high_open=True)
    n = len(xyz)
    ranks = [min(int(n * quantile), n - 1), min(int(n * (1.0 - quantile)), n - 1)]
    ordered = np.partition(xyz, ranks, axis=0)
    return ordered[ranks[0]].copy(), ordered[ranks[1]].copy()


def in_box(position: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """True when ``lo < position < hi`` on every axis (strict, as ``utils.out_of_room``).

    Checked: all three (3,) (a position with NaN is never inside)."""
    position, lo, hi = np.asarray(position), np.asarray(lo), np.asarray(hi)
    for name, value in (("position", position), ("lo", lo), ("hi", hi)):
        if value.shape != (3,):
            raise ValueError(f"in_box: {name} must be a (3,) point, got shape {value.shape}")
    return bool(np.all((lo < position) & (position < hi)))


# --------------------------------------------------------------------------- files


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"missing {what}: {path}")
    return path


def _first_bad_line(path: Path, columns: int) -> str:
    """Describe the first line of a numeric table that is not ``columns`` finite numbers (slow path)."""
    with open(path, "r", errors="replace") as f:
        for number, line in enumerate(f, 1):
            fields = line.split()
            if not fields:
                return f"line {number} is empty"
            if len(fields) != columns:
                return f"line {number} has {len(fields)} fields, expected {columns} (x y z r g b): {line.strip()[:80]!r}"
            try:
                values = [float(v) for v in fields]
            except ValueError:
                return f"line {number} is not {columns} numbers: {line.strip()[:80]!r}"
            if not all(np.isfinite(values)):
                return f"line {number} has a non-finite value: {line.strip()[:80]!r}"
    return "the file could not be parsed"


def read_point_cloud(path: str | os.PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read a whitespace-separated ``x y z r g b`` cloud (rgb 0–255), as both data sets store them.

    Returns:
      ``(xyz, rgb)``: (N, 3) float64 and (N, 3) uint8.

    Raises:
      FileNotFoundError: no such file.
      RealDataError: a line that is not six finite numbers (the message gives the line), rgb
        outside 0–255, or an empty file.
    """
    path = _require_file(Path(path), "point cloud")
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError:
        raise RealDataError(f"malformed point cloud {path}: {_first_bad_line(path, 6)}") from None
    if data.size == 0:
        raise RealDataError(f"point cloud {path} has no points")
    if data.shape[1] != 6:
        raise RealDataError(f"malformed point cloud {path}: {data.shape[1]} columns per line, expected 6 (x y z r g b)")
    if not np.all(np.isfinite(data)):
        raise RealDataError(f"malformed point cloud {path}: {_first_bad_line(path, 6)}")
    rgb = data[:, 3:]
    if rgb.min() < 0 or rgb.max() > 255:
        bad = int(np.flatnonzero((rgb < 0).any(axis=1) | (rgb > 255).any(axis=1))[0]) + 1
        raise RealDataError(f"malformed point cloud {path}: line {bad} has an rgb value outside 0-255")
    return data[:, :3].copy(), np.round(rgb).astype(np.uint8)


def _resize_axis_linear(image: np.ndarray, size: int, axis: int) -> np.ndarray:
    """``cv2.INTER_LINEAR`` along one axis: output i samples source (i + 0.5) · S/D − 0.5, edges clamped."""
    source = image.shape[axis]
    if source == size:
        return image
    x = (np.arange(size, dtype=np.float64) + 0.5) * (source / size) - 0.5
    x = np.clip(x, 0.0, source - 1.0)
    i0 = np.floor(x).astype(np.int64)
    i1 = np.minimum(i0 + 1, source - 1)
    shape = [1] * image.ndim
    shape[axis] = size
    frac = (x - i0).reshape(shape)
    # Gather the two source lines first, then convert: a 4096-wide source costs only its used lines.
    return np.take(image, i0, axis=axis).astype(np.float64) * (1.0 - frac) + np.take(image, i1, axis=axis) * frac


def resize_image(image: np.ndarray, height: int, width: int, *, method: str = "linear") -> np.ndarray:
    """Resize an 8-bit image (h, w, 3) -> uint8 (height, width, 3).

    ``method="linear"`` is OpenCV's default ``INTER_LINEAR`` (what the official loader uses;
    float weights here, so a value may differ from OpenCV's fixed-point result by one level);
    ``"area"`` averages the source pixels each output pixel covers (PIL's box filter), which
    does not alias when shrinking by large factors.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"resize_image expects a uint8 (h, w, 3) image, got {image.dtype} {image.shape}")
    validate.number("resize_image: height", height, integer=True, positive=True)
    validate.number("resize_image: width", width, integer=True, positive=True)
    if method == "linear":
        out = _resize_axis_linear(_resize_axis_linear(image, height, 0), width, 1).astype(np.float64)
        return np.clip(np.floor(out + 0.5), 0, 255).astype(np.uint8)
    if method == "area":
        return np.asarray(Image.fromarray(image).resize((width, height), resample=Image.Resampling.BOX))
    raise ValueError(f"unknown resize method {method!r}; expected 'linear' or 'area'")


def read_image(path: str | os.PathLike, *, height: int, width: int, method: str = "linear") -> np.ndarray:
    """Read a panorama (PNG / JPEG, 8-bit grey, RGB or RGBA) -> uint8 (height, width, 3).

    Raises:
      FileNotFoundError: no such file.
      RealDataError: not a readable 8-bit image, or not a 2:1 equirectangular panorama.
    """
    path = _require_file(Path(path), "panorama image")
    try:
        with Image.open(path) as img:
            mode = img.mode
            if mode not in ("RGB", "RGBA", "L", "LA", "P"):
                raise RealDataError(f"panorama {path} has image mode {mode!r}; expected 8-bit RGB, RGBA or grey")
            array = np.asarray(img.convert("RGB"))
    except (UnidentifiedImageError, OSError) as error:
        raise RealDataError(f"panorama {path} is not a readable image ({error})") from error
    h, w = array.shape[:2]
    if abs(w - 2 * h) > 1:
        raise RealDataError(f"panorama {path} is {w}x{h}, not a 2:1 equirectangular image")
    return resize_image(array, height, width, method=method)


# --------------------------------------------------------------------------- categories


def _normalise(name: str) -> str:
    return re.sub(r"[^0-9a-z]", "", name.lower())


def _check_categories(categories) -> None:
    """``categories`` maps "large" / "small" to sequences of room-type prefixes (strings)."""
    if not isinstance(categories, Mapping):
        raise TypeError(f"categories must map 'large' / 'small' to room-type prefixes, got {type(categories).__name__}")
    unknown = set(categories) - {"large", "small"}
    if unknown:
        raise ValueError(f"categories may only name 'large' and 'small', got {sorted(unknown)}")
    for category, prefixes in categories.items():
        if isinstance(prefixes, str) or not all(isinstance(p, str) for p in prefixes):
            raise TypeError(f"categories[{category!r}] must be a sequence of room-type prefixes (strings), "
                            f"got {prefixes!r}")


def _check_load_options(*, height, width, quantile: float = 0.05, resize: str = "linear", progress: bool = True,
                       cache_dir=None, categories=None) -> None:
    """The loaders' arguments, checked before any file is read (each error names the argument):
    the working size (integers >= 2, width = 2 height), ``quantile`` in [0, 0.5), ``resize``
    ``"linear"`` or ``"area"``, ``progress`` a bool, ``cache_dir`` a path or None,
    ``categories`` as :func:`room_category` takes them or None."""
    _check_size(height, width)
    validate.number("quantile", quantile, low=0, high=0.5, high_open=True)
    if resize not in ("linear", "area"):
        raise ValueError(f"unknown resize method {resize!r}; expected 'linear' or 'area'")
    validate.flag("progress", progress)
    if cache_dir is not None and not isinstance(cache_dir, (str, os.PathLike)):
        raise TypeError(f"cache_dir must be a path or None, got {type(cache_dir).__name__}")
    if categories is not None:
        _check_categories(categories)


def room_category(room_type: str, categories: Mapping[str, Sequence[str]]) -> Optional[str]:
    """The category (``"large"`` / ``"small"``) whose prefixes match ``room_type``, or None.

    Case and non-alphanumerics are ignored: ``"storage_room"`` matches ``"storageRoom"``,
    ``"wc"`` matches ``"WC"``, ``"wedding"`` matches ``"weddingHall"``.
    """
    _check_categories(categories)
    name = _normalise(room_type)
    found = [c for c, prefixes in categories.items() if any(name.startswith(_normalise(p)) for p in prefixes)]
    if len(found) > 1:
        raise ValueError(f"room type {room_type!r} matches several categories {found}")
    return found[0] if found else None


# --------------------------------------------------------------------------- cache


def cache_path(cache_dir: Path, dataset: str, dataset_root: Path, image: Path, height: int, width: int) -> Path:
    """Where the cache entry of ``image`` at ``height`` × ``width`` lives."""
    relative = Path(image).resolve().relative_to(Path(dataset_root).resolve())
    return Path(cache_dir) / f"{dataset}-{height}x{width}" / relative.with_suffix(".npz")


def _stat_key(path: Path) -> list:
    stat = path.stat()
    return [stat.st_size, stat.st_mtime_ns]


def _depth_key(frame: Frame, height: int, width: int, quantile: float) -> dict:
    return {"version": CACHE_VERSION, "height": height, "width": width, "quantile": quantile,
            "pose_sha256": io.sha256_file(frame.pose), "cloud": _stat_key(frame.cloud)}


def _image_key(frame: Frame, method: str) -> dict:
    return {"image": _stat_key(frame.image), "resize": method}


def _read_cache(path: Path, depth_key: dict, image_key: dict, height: int, width: int):
    """``(in_room, depth or None, image or None)`` from a valid entry, each None part stale; None if unusable."""
    try:
        arrays, meta = io.load_arrays(path)
    except FileNotFoundError:
        return None
    except io.CorruptFileError:
        return None
    if meta.get("depth_key") != depth_key:
        return None
    in_room = bool(meta.get("in_room"))
    depth = arrays.get("depth") if in_room else None
    if in_room and (depth is None or depth.shape != (height, width) or depth.dtype != np.float32):
        return None
    image = arrays.get("image") if meta.get("image_key") == image_key else None
    if image is not None and (image.shape != (height, width, 3) or image.dtype != np.uint8):
        image = None
    return in_room, depth, image


def frame_depth(frame: Frame, xyz: np.ndarray, box: Tuple[np.ndarray, np.ndarray], *, height: int,
                width: int) -> Optional[np.ndarray]:
    """Ground-truth range (H, W) float32 of one frame from its room's cloud (N, 3), or None when
    the camera lies outside the cloud's quantile ``box`` (the official out-of-room filter)."""
    if not in_box(frame.translation, *box):
        return None
    return project_depth(camera_points(xyz, frame.translation, frame.rotation), height=height, width=width)


# --------------------------------------------------------------------------- splits


def _check_size(height: int, width: int) -> None:
    for name, value in (("height", height), ("width", width)):
        validate.number(name, value, integer=True, low=2)
    if width != 2 * height:
        raise ValueError(f"an equirectangular working size needs width = 2 height, got {height}x{width}")


def build_real_splits(
    frames: Sequence[Frame],
    *,
    dataset: str,
    dataset_root: Path,
    height: int,
    width: int,
    categories: Mapping[str, Sequence[str]],
    quantile: float = 0.05,
    cache_dir: Optional[Path] = None,
    resize: str = "linear",
    progress: bool = True,
) -> Dict[str, Split]:
    """Images, projected depth and room ids of ``frames`` -> ``{"target", "large", "small"}`` splits.

    Every frame whose camera passes the out-of-room filter is in ``target``; those of rooms
    whose type is in a category are also in that category's split. ``scene_ids`` index the
    data set's rooms (sorted room keys), the same in all three splits. Frames keep their
    given order. Depth and resized images come from the cache when valid, else they are made
    (each room's cloud is parsed at most once) and cached.
    """
    _check_size(height, width)
    if not frames:
        raise RealDataError(f"no panoramas found for {dataset} under {dataset_root}")
    cache_root = Path(cache_dir) if cache_dir is not None else default_cache_dir() / "real"
    rooms = sorted({f.room for f in frames})
    room_ids = {room: i for i, room in enumerate(rooms)}

    results: List[Optional[Tuple[np.ndarray, np.ndarray]]] = [None] * len(frames)
    pending: Dict[Path, List[int]] = collections.defaultdict(list)  # cloud -> frames needing depth
    entries = []
    bar = tqdm(total=len(frames), desc=f"{dataset} {height}x{width}", unit="pano", disable=not progress, leave=False)
    for i, frame in enumerate(frames):
        path = cache_path(cache_root, dataset, dataset_root, frame.image, height, width)
        depth_key, image_key = _depth_key(frame, height, width, quantile), _image_key(frame, resize)
        cached = _read_cache(path, depth_key, image_key, height, width)
        entries.append((path, depth_key, image_key))
        if cached is None:
            pending[frame.cloud].append(i)
            continue
        in_room, depth, image = cached
        if in_room:
            if image is None:  # only the image went stale: no cloud needed
                image = read_image(frame.image, height=height, width=width, method=resize)
                _write_cache(path, depth_key, image_key, depth, image)
            results[i] = (image, depth)
        bar.update(1)

    for cloud, indices in pending.items():
        xyz, _ = read_point_cloud(cloud)
        box = quantile_box(xyz, quantile=quantile)
        for i in indices:
            frame = frames[i]
            path, depth_key, image_key = entries[i]
            depth = frame_depth(frame, xyz, box, height=height, width=width)
            image = None if depth is None else read_image(frame.image, height=height, width=width, method=resize)
            _write_cache(path, depth_key, image_key, depth, image)
            if depth is not None:
                results[i] = (image, depth)
            bar.update(1)
        del xyz
    bar.close()

    kept = [i for i, r in enumerate(results) if r is not None]
    if not kept:
        raise RealDataError(
            f"every one of the {len(frames)} {dataset} cameras under {dataset_root} lies outside its room's "
            f"{quantile:.0%}-{1 - quantile:.0%} quantile box: poses and clouds do not match")
    images = np.stack([results[i][0] for i in kept]).astype(np.float32) / np.float32(255.0)
    depths = np.stack([results[i][1] for i in kept]).astype(np.float32)
    scene_ids = np.array([room_ids[frames[i].room] for i in kept], dtype=np.int32)
    positions = np.stack([frames[i].translation for i in kept]).astype(np.float32)
    target = Split(name="target", images=images, depths=depths, scene_ids=scene_ids, positions=positions)
    labels = np.array([room_category(frames[i].room_type, categories) or "" for i in kept])
    splits = {"target": target}
    for name in ("large", "small"):
        subset = target.subset(np.flatnonzero(labels == name))
        splits[name] = subset.replace(name=name)
        if len(subset) == 0:
            warnings.warn(f"{dataset}: no kept panorama is in a {name!r} room (room types "
                          f"{sorted({f.room_type for f in frames})}); the {name}_scene shift has no data",
                          RuntimeWarning, stacklevel=2)
    return splits


def _write_cache(path: Path, depth_key: dict, image_key: dict, depth: Optional[np.ndarray],
                 image: Optional[np.ndarray]) -> None:
    arrays = {} if depth is None else {"depth": depth.astype(np.float32), "image": image}
    meta = {"depth_key": depth_key, "image_key": image_key, "in_room": depth is not None}
    io.save_arrays(path, arrays, metadata=meta)


def _dataset_root(name: str, root: str | os.PathLike) -> Path:
    """``root/<name>`` (root is the official ``data/`` folder), or ``root`` itself if it is named ``name``."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"no data root {root}")
    if (root / name).is_dir():
        return root / name
    if root.name == name and root.is_dir():
        return root
    raise FileNotFoundError(f"no {name} data set under {root}: expected the folder {root / name}")


def load_frames(name: str, root: str | os.PathLike, list_frames: Callable[[Path], Sequence[Frame]], *,
                categories: Optional[Mapping[str, Sequence[str]]] = None, **options) -> Dict[str, Split]:
    """One data set's ``{"target", "large", "small"}`` splits, its frames listed by its layout.

    Args:
      name: the data set's folder name and key of :data:`ROOM_CATEGORIES` (``"stanford"``).
      root: the folder holding ``<name>/`` (the official code's ``data/``), or that folder itself.
      list_frames: the layout's ``folder -> frames`` (``stanford.list_stanford_frames``).
      categories: ``{"large": prefixes, "small": prefixes}``; default ``ROOM_CATEGORIES[name]``.
      options: ``height``, ``width`` and optionally ``progress``, ``cache_dir``, ``quantile``,
        ``resize`` of :func:`build_real_splits` (``pcal_jax.data.real.load_real_dataset`` documents them).
    """
    _check_load_options(categories=categories, **options)
    dataset_root = _dataset_root(name, root)
    frames = list_frames(dataset_root)
    categories = ROOM_CATEGORIES[name] if categories is None else categories
    return build_real_splits(frames, dataset=name, dataset_root=dataset_root, categories=categories, **options)
