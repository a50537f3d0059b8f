"""OmniScenes in the layout the official code reads.

::

    omniscenes/
      {split}_pano/{video}/*.jpg        video = {capture}_{room_type}_{room_no}_..., e.g.
                                        turtlebot_pyebaekRoom_1_scene_2
      {split}_pose/{video}/*.txt        the image's name with .jpg -> .txt: a 3 x 4 [R | t]
      pcd/{room_type}_{room_no}.txt     x y z r g b per line (rgb 0-255)

The pose (``data_utils.obtain_gt_omniscenes``): ``R = M[:, :3]``, ``t = M[:, 3]``; the
official camera-frame points are ``(xyz − t) Rᵀ``. ``pcal_jax.data.real_common`` turns them into
our camera frame. The paper evaluates on the ``turtlebot`` split.

Images are ordered as the official ``get_filename`` (sorted paths). Where the official
code finds the pose by replacing *every* "pano" in the path, we replace only the
``{split}_pano`` folder (a data root whose path contains "pano" works).
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

from pcal_jax.data.real_common import Frame, RealDataError, load_frames
from pcal_jax.data.splits import Split

__all__ = ["parse_video_name", "read_omniscenes_pose", "pose_path", "cloud_path", "list_omniscenes_frames",
           "load_omniscenes"]

_SPLIT_PATTERN = re.compile(r"^\w+$")


def parse_video_name(folder: Path) -> Tuple[str, str]:
    """``(room_type, room_no)``: fields 1 and 2 of a video folder's name split at "_"."""
    fields = Path(folder).name.split("_")
    if len(fields) < 3 or not fields[1] or not fields[2]:
        raise RealDataError(
            f"unexpected folder {folder}: OmniScenes videos are named {{capture}}_{{room_type}}_{{room_no}}_..., "
            "e.g. turtlebot_pyebaekRoom_1_scene_2")
    return fields[1], fields[2]


def read_omniscenes_pose(path: str | os.PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """``(translation (3,), rotation (3, 3))`` float64 of a 3 × 4 ``[R | t]`` text pose.

    Raises:
      FileNotFoundError: no such file.
      RealDataError: not 3 rows of 4 finite numbers, or R not a rotation (orthonormal within
        1e-2, determinant > 0), which would make the ground truth meaningless.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing pose file: {path}")
    try:
        matrix = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise RealDataError(f"malformed pose {path}: expected 3 lines of 4 numbers ([R | t]) ({error})") from None
    if matrix.shape != (3, 4):
        raise RealDataError(f"malformed pose {path}: expected a 3 x 4 [R | t] matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise RealDataError(f"malformed pose {path}: non-finite entries")
    rotation, translation = matrix[:, :3], matrix[:, 3]
    error = np.abs(rotation.T @ rotation - np.eye(3)).max()
    if error > 1e-2 or np.linalg.det(rotation) <= 0:
        raise RealDataError(f"malformed pose {path}: [R | t] has an R that is not a rotation "
                            f"(|RᵀR − I| = {error:.3g}, det {np.linalg.det(rotation):.3g})")
    return translation, rotation


def pose_path(omniscenes_root: Path, split: str, video: str, image_name: str) -> Path:
    """The pose file of one image: ``{split}_pose/{video}/{name}.txt``."""
    return Path(omniscenes_root) / f"{split}_pose" / video / (Path(image_name).stem + ".txt")


def cloud_path(omniscenes_root: Path, room_type: str, room_no: str) -> Path:
    """The point cloud of one room."""
    return Path(omniscenes_root) / "pcd" / f"{room_type}_{room_no}.txt"


def _check_split(split: str) -> None:
    if not isinstance(split, str) or not _SPLIT_PATTERN.match(split):
        raise ValueError(f"OmniScenes split must be a folder prefix like 'turtlebot', got {split!r}")


def list_omniscenes_frames(omniscenes_root: str | os.PathLike, *, split: str = "turtlebot") -> List[Frame]:
    """Every panorama of ``{split}_pano`` with its pose, in the official (sorted-path) order.

    Raises:
      FileNotFoundError: a missing folder, pose file or room point cloud (named).
      RealDataError: a file or folder that does not fit the layout, or a malformed pose (named).
    """
    _check_split(split)
    root = Path(omniscenes_root)
    pano = root / f"{split}_pano"
    if not pano.is_dir():
        found = sorted(p.name[: -len("_pano")] for p in root.glob("*_pano") if p.is_dir())
        raise FileNotFoundError(f"missing folder {pano} (OmniScenes split {split!r}; splits found: {found})")
    frames = []
    for video in sorted(pano.iterdir()):
        if video.name.startswith("."):
            continue
        if not video.is_dir():
            raise RealDataError(f"unexpected file {video}: {pano} should hold only video folders")
        room_type, room_no = parse_video_name(video)
        cloud = cloud_path(root, room_type, room_no)
        for image in sorted(video.iterdir()):
            if image.name.startswith("."):
                continue
            if not image.is_file() or image.suffix != ".jpg":
                raise RealDataError(f"unexpected entry {image}: OmniScenes videos hold only .jpg panoramas")
            pose = pose_path(root, split, video.name, image.name)
            frames.append(Frame.checked(image, pose, cloud, room=f"{room_type}_{room_no}",
                                        room_type=room_type, read_pose=read_omniscenes_pose))
    if not frames:
        raise RealDataError(f"no OmniScenes panoramas (*.jpg) under {pano}")
    return frames


def load_omniscenes(root: str | os.PathLike, *, height: int, width: int, split: str = "turtlebot",
                    **kwargs) -> Dict[str, Split]:
    """OmniScenes' ``{split}_pano`` captures as ``{"target", "large", "small"}`` splits; ``kwargs``
    as ``pcal_jax.data.real.load_real_dataset``, which calls this."""
    _check_split(split)  # before any file is read, as load_frames checks the other arguments
    return load_frames("omniscenes", root, functools.partial(list_omniscenes_frames, split=split), height=height,
                       width=width, **kwargs)
