"""Map-free localization of a query panorama against one RGB-D reference (paper §4.2, A.3).

``build_map`` renders the reference (image, depth) at N_t translations × N_r yaws in one jit
call and keeps each view's global descriptor; ``localize`` retrieves the best map views for a
query (``LocalizationConfig.retrieval``: a grey thumbnail, or the depth network's own encoder
features), matches local features between the query and each candidate view re-rendered at
full resolution, lifts the candidates' matched pixels to 3-D with their synthesized depth, and
solves the query's pose with panoramic PnP-RANSAC + refinement. Stand-ins for the paper's
learned parts (no weights offline): a yaw-invariant correlation of a thumbnail or of the
network's features for NetVLAD (``retrieval``), OpenCV SIFT for SuperPoint (``matching``);
pycolmap for the pose (``pose``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import validate
from pcal_jax.tasks.localization import matching, pose, retrieval, synthesis

__all__ = ["LocalizationConfig", "Map", "Localization", "build_map", "retrieve", "localize", "downsample_depth", "pose_errors"]


@dataclasses.dataclass(frozen=True)
class LocalizationConfig:
    """Every knob of the pipeline (defaults: the paper's N_t = 100, N_r = 8).

    grid_extent, grid_size, num_yaws: map poses, a grid_size² xy grid over ±grid_extent m
      around the reference × num_yaws yaws (``synthesis.grid_poses``).
    map_height, map_width: resolution at which the map's N_t·N_r views are rendered for
      retrieval (the reference is area-averaged to it); candidates are re-rendered at the
      reference's own resolution for local features.
    retrieval: the global descriptor, ``"thumbnail"`` (a grey thumb_height × thumb_width
      thumbnail; the default, it retrieves better: ``retrieval``'s docstring) or ``"network"`` (the depth network's bottleneck features: pass
      ``network=retrieval.make_network_descriptor(model, variables)`` to ``build_map``).
    thumb_height, thumb_width: thumbnail size (must divide map and query sizes).
    top_k: candidate views matched per query (distinct translations).
    max_features, contrast_threshold, ratio: SIFT keypoints per image, OpenCV's contrast
      threshold, Lowe's ratio.
    max_error: RANSAC threshold in pixels at the query's resolution; min_inliers: fewer is a
      failure.
    max_depth: the splat's soft z-buffer scale; map_batch_size: views splatted at once.
    """

    grid_extent: float = 3.0
    grid_size: int = 10
    num_yaws: int = 8
    map_height: int = 64
    map_width: int = 128
    retrieval: str = "thumbnail"
    thumb_height: int = 16
    thumb_width: int = 32
    top_k: int = 5
    max_features: int = 4000
    contrast_threshold: float = 0.02
    ratio: float = 0.8
    max_error: float = 4.0
    min_inliers: int = 20
    max_depth: float = 20.0
    map_batch_size: int = 100

    def __post_init__(self):
        for name in ("grid_size", "num_yaws", "map_height", "map_width", "thumb_height", "thumb_width", "top_k",
                     "max_features", "min_inliers", "map_batch_size"):
            validate.number(f"LocalizationConfig.{name}", getattr(self, name), integer=True, positive=True)
        if self.map_height % self.thumb_height or self.map_width % self.thumb_width:
            raise ValueError(f"LocalizationConfig: thumbnail {self.thumb_height}x{self.thumb_width} must divide the "
                             f"map size {self.map_height}x{self.map_width}")
        validate.number("LocalizationConfig.ratio", self.ratio, low=0, high=1, low_open=True)
        validate.one_of("LocalizationConfig.retrieval", self.retrieval, tuple(retrieval.DESCRIPTORS))


class Map(NamedTuple):
    """A reference's map: image (H, W, 3) and depth (H, W) at full resolution, the views'
    poses rotations (N, 3, 3) / translations (N, 3) and global descriptors (N, h, w[, C]);
    ``describe`` maps map-size images (B, h_map, w_map, 3) to such descriptors (the query's
    too)."""

    image: jax.Array
    depth: jax.Array
    rotations: np.ndarray
    translations: np.ndarray
    descriptors: jax.Array
    num_yaws: int
    describe: Callable


class Localization(NamedTuple):
    """``pose``: the PoseResult; ``candidates``: the view indices matched (best first);
    ``query_xy`` (M, 2) / ``points`` (M, 3): the pooled correspondences, ``view_of`` (M,) the
    candidate (position in ``candidates``) each came from, ``view_xy`` (M, 2) its pixel there."""

    pose: pose.PoseResult
    candidates: np.ndarray
    query_xy: np.ndarray
    points: np.ndarray
    view_of: np.ndarray
    view_xy: np.ndarray


def downsample_depth(depth: jax.Array, factor: int) -> jax.Array:
    """Mean of the valid ranges over factor × factor blocks: (H, W) -> (H/f, W/f); 0 where none."""
    h, w = depth.shape
    if h % factor or w % factor:
        raise ValueError(f"downsample_depth: {h}x{w} is not divisible by factor {factor}")
    blocks = depth.reshape(h // factor, factor, w // factor, factor)
    count = (blocks > 0).sum(axis=(1, 3))
    return jnp.where(count > 0, blocks.sum(axis=(1, 3)) / jnp.maximum(count, 1), 0.0)


@functools.partial(jax.jit, static_argnames=("thumb", "batch_size", "max_depth"))
def _descriptors(image, depth, rotations, translations, *, thumb, batch_size, max_depth):
    """(N, h, w) global descriptors of the N views of (image, depth): one jit call."""
    views, _, _ = synthesis.synthesize_views(image, depth, rotations, translations, fill_holes=True,
                                             max_depth=max_depth, batch_size=batch_size)
    return retrieval.thumbnail_descriptor(views, *thumb)


def _factor(height: int, width: int, to_height: int, to_width: int) -> int:
    if height % to_height or width % to_width or height // to_height != width // to_width:
        raise ValueError(f"the reference {height}x{width} must be an integer multiple of the map size "
                         f"{to_height}x{to_width} (same factor on both axes)")
    return height // to_height


@functools.partial(jax.jit, static_argnames=("batch_size", "max_depth"))
def _views(image, depth, rotations, translations, *, batch_size, max_depth):
    return synthesis.synthesize_views(image, depth, rotations, translations, fill_holes=True, max_depth=max_depth,
                                      batch_size=batch_size)[0]


def build_map(image, depth, config: LocalizationConfig = LocalizationConfig(), *,
              network: Optional[Callable] = None) -> Map:
    """The map of one reference panorama.

    Args:
      image: (H, W, 3) reference image in [0, 1]; depth: (H, W) its range map (predicted, or
        ground truth), at the same resolution (upsample a predicted depth first:
        ``synthesis.resize_panorama``). H × W must be a multiple of the map size.
      network: for ``config.retrieval == "network"``, the descriptor function of
        ``retrieval.make_network_descriptor`` (ignored for the thumbnail).

    Returns:
      A :class:`Map`; its N_t·N_r views are synthesized (and, for the thumbnail, described)
      in one jit call; network descriptors are computed ``map_batch_size`` views at a time.
    """
    image, depth = jnp.asarray(image, jnp.float32), jnp.asarray(depth, jnp.float32)
    if image.ndim != 3 or image.shape[-1] != 3 or depth.shape != image.shape[:2]:
        raise ValueError(f"build_map: image (H, W, 3) and depth (H, W) expected, got {image.shape} and {depth.shape}")
    factor = _factor(*image.shape[:2], config.map_height, config.map_width)
    low_image = synthesis.area_downsample(image, factor)
    low_depth = downsample_depth(depth, factor)
    rotations, translations = synthesis.grid_poses(config.grid_extent, config.grid_size, config.num_yaws)
    batch = min(config.map_batch_size, len(rotations))
    poses = (jnp.asarray(rotations), jnp.asarray(translations))
    if config.retrieval == "thumbnail":
        thumb = (config.thumb_height, config.thumb_width)
        describe = functools.partial(retrieval.thumbnail_descriptor, height=thumb[0], width=thumb[1])
        descriptors = _descriptors(low_image, low_depth, *poses, thumb=thumb, batch_size=batch,
                                   max_depth=config.max_depth)
    else:
        if network is None or not callable(network):
            raise ValueError('build_map: LocalizationConfig.retrieval = "network" needs '
                             "network=retrieval.make_network_descriptor(model, variables)")
        describe = network
        views = _views(low_image, low_depth, *poses, batch_size=batch, max_depth=config.max_depth)
        descriptors = jnp.concatenate([describe(views[i:i + batch]) for i in range(0, len(views), batch)])
    return Map(image, depth, rotations, translations, descriptors, config.num_yaws, describe)


def _lift(xy: np.ndarray, depth: np.ndarray, valid: np.ndarray, rotation: np.ndarray, translation: np.ndarray):
    """Pixels (K, 2) of a view -> (points (K, 3) in the map frame, ok (K,) bool): nearest pixel's range."""
    height, width = depth.shape
    xi = np.mod(np.round(xy[:, 0]).astype(np.int64), width)
    yi = np.clip(np.round(xy[:, 1]).astype(np.int64), 0, height - 1)
    d = depth[yi, xi]
    ok = valid[yi, xi] & (d > 0)
    u = (xy[:, 0] + 0.5) / width * 2 * np.pi - np.pi
    v = (xy[:, 1] + 0.5) / height * np.pi - np.pi / 2
    rays = np.stack([np.cos(v) * np.sin(u), np.cos(v) * np.cos(u), -np.sin(v)], axis=1)
    return (rays * d[:, None]) @ rotation.T + translation, ok


def retrieve(query, world: Map, config: LocalizationConfig = LocalizationConfig(), *, k: Optional[int] = None):
    """Global retrieval alone: the indices (≤ k,) of the best map views for a query, best first.

    The query (H, W, 3), the map reference's size, is area-averaged to the map size and
    described as the map's views were (``world.describe``); each of the ``k`` (default
    ``config.top_k``) best translations comes with its best-aligned yaw
    (``retrieval.top_translations``).
    """
    query = jnp.asarray(query, jnp.float32)
    if query.shape != tuple(world.image.shape):
        raise ValueError(f"retrieve: query must be {tuple(world.image.shape)} like the map's reference, got {query.shape}")
    factor = _factor(*query.shape[:2], config.map_height, config.map_width)
    q_desc = world.describe(synthesis.area_downsample(query, factor)[None])[0]
    scores, shifts = retrieval.yaw_correlation(q_desc, world.descriptors)
    return retrieval.top_translations(np.asarray(scores), np.asarray(shifts), world.num_yaws,
                                      config.top_k if k is None else k)


def localize(query, world: Map, config: LocalizationConfig = LocalizationConfig(), *, seed: int = 0) -> Localization:
    """Localize one query panorama (H, W, 3) against a map (same H × W as the map's reference).

    Returns:
      A :class:`Localization`; its ``pose.success`` is False with a reason when retrieval
      gives nothing to match, or there are too few matches or inliers (e.g. no overlap).
    """
    query = np.asarray(query, np.float32)
    if query.shape != tuple(world.image.shape):
        raise ValueError(f"localize: query must be {tuple(world.image.shape)} like the map's reference, got {query.shape}")
    height, width = query.shape[:2]
    candidates = retrieve(query, world, config)
    views, depths, valid = synthesis.synthesize_views(world.image, world.depth, jnp.asarray(world.rotations[candidates]),
                                                      jnp.asarray(world.translations[candidates]), fill_holes=True,
                                                      max_depth=config.max_depth)
    views, depths, valid = np.asarray(views), np.asarray(depths), np.asarray(valid)
    q_xy, q_desc_local = matching.sift_features(query, max_features=config.max_features,
                                                contrast_threshold=config.contrast_threshold)
    all_q, all_p, all_view, all_vxy = [], [], [], []
    for n, index in enumerate(candidates):
        v_xy, v_desc = matching.sift_features(views[n], valid[n], max_features=config.max_features,
                                              contrast_threshold=config.contrast_threshold)
        pairs = matching.match_descriptors(q_desc_local, v_desc, ratio=config.ratio)
        if not len(pairs):
            continue
        points, ok = _lift(v_xy[pairs[:, 1]], depths[n], valid[n], world.rotations[index], world.translations[index])
        all_q.append(q_xy[pairs[ok, 0]])
        all_p.append(points[ok])
        all_vxy.append(v_xy[pairs[ok, 1]])
        all_view.append(np.full(int(ok.sum()), n))
    cat = lambda parts, cols: np.concatenate(parts) if parts else np.zeros((0, cols))  # noqa: E731
    q_pts, m_pts, v_pts = cat(all_q, 2), cat(all_p, 3), cat(all_vxy, 2)
    view_of = np.concatenate(all_view) if all_view else np.zeros(0, np.int64)
    if len(q_xy) == 0:
        result = pose.failure("no keypoints in the query")
    else:
        result = pose.estimate_pose(q_pts, m_pts, height, width, max_error=config.max_error,
                                    min_inliers=config.min_inliers, seed=seed)
    return Localization(result, candidates, q_pts, m_pts, view_of, v_pts)


def pose_errors(rotation: np.ndarray, translation: np.ndarray, true_rotation: np.ndarray,
                true_translation: np.ndarray) -> Tuple[float, float]:
    """(translation error in metres, rotation error in degrees) of an estimated camera pose."""
    t_err = float(np.linalg.norm(np.asarray(translation) - np.asarray(true_translation)))
    relative = np.asarray(rotation).T @ np.asarray(true_rotation)
    cos = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
    return t_err, float(np.degrees(np.arccos(cos)))
