"""Stanford 2D-3D-S in the layout the official code reads.

::

    stanford/
      pano/area_N/camera_{id}_{room_type}_{room_no}_frame_equirectangular_domain_rgb.png
      pcd/area_N/{room_type}_{room_no}.txt          x y z r g b per line (rgb 0-255)
      pose/area_N/camera_{id}_{room_type}_{room_no}_frame_equirectangular_domain_pose.json
                                                     {"camera_location": [3], "final_camera_rotation": [3], ...}

The pose (``data_utils.obtain_gt_stanford``): ``r = Rotation.from_euler("xyz", a).as_matrix()``,
its columns reordered to ``[2, 0, 1]``, inverted, then left-multiplied by
``diag(−1, −1, 1)``: that is the official rotation R, and the official camera-frame
points are ``(xyz − t) Rᵀ`` with t = ``camera_location``. ``pcal_jax.data.real_common`` turns
them into our camera frame. The ``area_N`` folder of an image names its pose and cloud
folders (so ``area_5a`` works too); the official code's special branch for area numbers
≥ 10 (an extra per-room transformation file) is not supported.

Images are ordered as the official ``get_filename``: sorted paths, then (stable) by
``{area}_{room_type}_{room_no}``.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from pcal_jax.data.real_common import Frame, RealDataError, load_frames
from pcal_jax.data.splits import Split

__all__ = ["IMAGE_PATTERN", "parse_image_name", "stanford_rotation", "read_stanford_pose", "pose_path",
           "cloud_path", "list_stanford_frames", "load_stanford"]

# camera_{id}_{room_type}_{room_no}_frame_equirectangular_domain_{kind}.png, kind "rgb" in the release.
IMAGE_PATTERN = re.compile(r"^camera_([^_]+)_([^_]+)_([^_]+)_frame_equirectangular_domain_[^_]+\.png$")
_AREA_PATTERN = re.compile(r"^area_\w+$")
_FLIP = np.diag([-1.0, -1.0, 1.0])


def parse_image_name(path: Path) -> Tuple[str, str, str]:
    """``(camera_id, room_type, room_no)`` of a panorama's file name; RealDataError if it has another form."""
    match = IMAGE_PATTERN.match(Path(path).name)
    if match is None:
        raise RealDataError(
            f"unexpected file {path}: Stanford panoramas are named "
            "camera_{id}_{room_type}_{room_no}_frame_equirectangular_domain_rgb.png")
    return match.group(1), match.group(2), match.group(3)


def stanford_rotation(euler) -> np.ndarray:
    """The official rotation (3, 3) of a ``final_camera_rotation`` (Euler 'xyz', radians).

    ``diag(−1, −1, 1) · inv(r[:, [2, 0, 1]])`` with ``r = Rotation.from_euler('xyz', euler)``;
    official camera-frame points are ``R (x − t)``. Checked: ``euler`` three finite numbers.
    """
    angles = np.asarray(euler, dtype=np.float64)
    if angles.shape != (3,) or not np.isfinite(angles).all():
        raise ValueError(f"stanford_rotation: euler must be 3 finite angles (radians), got {euler!r}")
    r = Rotation.from_euler("xyz", angles).as_matrix()
    reordered = r[:, [2, 0, 1]]
    # A cyclic column permutation of a rotation is a rotation: its inverse is its transpose.
    return _FLIP @ reordered.T


def _vector(data: dict, key: str, path: Path) -> np.ndarray:
    if key not in data:
        raise RealDataError(f"malformed pose {path}: no {key!r} entry")
    value = data[key]
    if not isinstance(value, list) or len(value) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise RealDataError(f"malformed pose {path}: {key!r} must be 3 finite numbers, got {value!r}")
    return np.asarray(value, dtype=np.float64)


def read_stanford_pose(path: str | os.PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """``(translation (3,), rotation (3, 3))`` float64 of a pose JSON (see :func:`stanford_rotation`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing pose file: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise RealDataError(f"malformed pose {path}: not valid JSON ({error})") from error
    if not isinstance(data, dict):
        raise RealDataError(f"malformed pose {path}: expected a JSON object")
    location = _vector(data, "camera_location", path)
    rotation = stanford_rotation(_vector(data, "final_camera_rotation", path))
    return location, rotation


def pose_path(stanford_root: Path, area: str, camera_id: str, room_type: str, room_no: str) -> Path:
    """The pose JSON of one panorama."""
    name = f"camera_{camera_id}_{room_type}_{room_no}_frame_equirectangular_domain_pose.json"
    return Path(stanford_root) / "pose" / area / name


def cloud_path(stanford_root: Path, area: str, room_type: str, room_no: str) -> Path:
    """The point cloud of one room."""
    return Path(stanford_root) / "pcd" / area / f"{room_type}_{room_no}.txt"


def _check_area(area: Optional[str]) -> None:
    if area is not None and (not isinstance(area, str) or not _AREA_PATTERN.match(area)):
        raise ValueError(f"Stanford area must be a folder name like 'area_3', got {area!r}")


def _area_folders(pano: Path, area: Optional[str]) -> List[Path]:
    _check_area(area)
    if not pano.is_dir():
        raise FileNotFoundError(f"missing folder {pano} (Stanford panoramas, pano/area_N/*.png)")
    if area is not None:
        folder = pano / area
        if not folder.is_dir():
            raise FileNotFoundError(f"missing folder {folder} (Stanford area {area!r})")
        return [folder]
    folders = []
    for entry in sorted(pano.iterdir()):
        if entry.name.startswith("."):
            continue
        if not entry.is_dir() or not _AREA_PATTERN.match(entry.name):
            raise RealDataError(f"unexpected entry {entry}: {pano} should hold only area_N folders")
        folders.append(entry)
    if not folders:
        raise RealDataError(f"no area_N folders in {pano}")
    return folders


def list_stanford_frames(stanford_root: str | os.PathLike, *, area: Optional[str] = None) -> List[Frame]:
    """Every panorama of the data set (or of one ``area``) with its pose, in the official order.

    Raises:
      FileNotFoundError: a missing folder, pose file or room point cloud (named).
      RealDataError: a file whose name or content does not fit the layout (named).
    """
    root = Path(stanford_root)
    images = []
    for folder in _area_folders(root / "pano", area):
        for path in sorted(folder.iterdir()):
            if path.name.startswith("."):
                continue
            if not path.is_file():
                raise RealDataError(f"unexpected folder {path}: {folder} should hold only panorama PNGs")
            camera_id, room_type, room_no = parse_image_name(path)
            images.append((path, folder.name, camera_id, room_type, room_no))
    # The official order: sorted paths, then a stable sort by area_roomtype_roomno.
    images.sort(key=lambda item: str(item[0]))
    images.sort(key=lambda item: f"{item[1]}_{item[3]}_{item[4]}")
    frames = []
    for path, area_name, camera_id, room_type, room_no in images:
        pose = pose_path(root, area_name, camera_id, room_type, room_no)
        cloud = cloud_path(root, area_name, room_type, room_no)
        frames.append(Frame.checked(path, pose, cloud, room=f"{area_name}/{room_type}_{room_no}",
                                    room_type=room_type, read_pose=read_stanford_pose))
    if not frames:
        raise RealDataError(f"no Stanford panoramas (*.png) under {root / 'pano'}")
    return frames


def load_stanford(root: str | os.PathLike, *, height: int, width: int, area: Optional[str] = None,
                  **kwargs) -> Dict[str, Split]:
    """Stanford 2D-3D-S (every area, or one ``area`` folder) as ``{"target", "large", "small"}``
    splits; ``kwargs`` as ``pcal_jax.data.real.load_real_dataset``, which calls this."""
    _check_area(area)  # before any file is read, as load_frames checks the other arguments
    return load_frames("stanford", root, functools.partial(list_stanford_frames, area=area), height=height,
                       width=width, **kwargs)
