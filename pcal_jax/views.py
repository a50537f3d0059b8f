"""The augmentation batch: N synthetic views of one panorama (§3.2, the official ``generate_synth_view``).

Each view is either a rigid re-rendering of the image at a random nearby pose (forward splat
with the predicted depth, ``warp.synthesize_view``) or, for a scene that Eq. 1's rule calls
small or large, a random pano stretch of the image toward the training rooms' scale
(``stretch.view_factor``). Every field is unbatched; vmap over images for a batch.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from pcal_jax import stretch, validate, warp
from pcal_jax.stretch import SceneSize, SceneSizeRule

Array = jax.Array

__all__ = ["ViewConfig", "Views", "make_views"]


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """How the synthetic views are made.

    num_views: N_aug views per image.
    max_translation: a view's camera offset is U(−t, t) metres per axis (official: 0.5).
    splat_max_depth: the splat weight is exp(−2 d / splat_max_depth) (official: 20).
    fill_holes: a departure from the official code, which leaves the splat's holes black:
      fill them in the view *image* (push-pull) so the network sees no black speckle; the
      losses still use only valid pixels (docs/decisions.md).
    per_loss: each of the Chamfer and normal terms gets its own ``num_views`` views, so an
      image has 2·N views and the step twice the view forwards: the official code's form
      (one fresh pose per loss per sample), hence the default. False: every view serves both
      terms, half the view work (the ``default`` and ``smoke`` presets; docs/decisions.md
      entry 9). Only ours and tent have both terms; the other view-based methods ignore it.
    """

    num_views: int = 10
    max_translation: float = 0.5
    splat_max_depth: float = 20.0
    fill_holes: bool = False
    per_loss: bool = True

    def __post_init__(self):
        """Types and ranges of every field (``validate``): InvalidValue naming the field and value."""
        validate.number("ViewConfig.num_views", self.num_views, integer=True, low=0)
        validate.number("ViewConfig.max_translation", self.max_translation, low=0)
        validate.number("ViewConfig.splat_max_depth", self.splat_max_depth, positive=True)  # exp(-2 d / 0) is NaN
        validate.flag("ViewConfig.fill_holes", self.fill_holes)
        validate.flag("ViewConfig.per_loss", self.per_loss)

    @property
    def views_per_image(self) -> int:
        """Views made per image for the Chamfer and normal terms: N, or 2·N with ``per_loss``."""
        return self.num_views * (2 if self.per_loss else 1)


class Views(NamedTuple):
    """N synthetic views of one panorama (batched: a leading B axis on every field).

    images (N, H, W, 3); valid (N, H, W) where the view's geometry is known; rotation (N, 3, 3)
    and translation (N, 3): the view transform ``Rᵀ (p − t)`` taking the source camera's
    points into the view (a rigid pose, or ``diag(k, k, 1)`` for a stretch); is_stretch (N,)
    bool; k (N,) the stretch factor (1 for pose views); splat_depth (N, H, W) the range the
    splat carried (0 for stretch views).
    """

    images: Array
    valid: Array
    rotation: Array
    translation: Array
    is_stretch: Array
    k: Array
    splat_depth: Array


def _one_view(key: Array, image: Array, depth: Array, size: SceneSize, sigma: float, config: ViewConfig):
    key_pose, key_k = jax.random.split(key)
    rotation, translation = warp.sample_relative_pose(key_pose, max_translation=config.max_translation)
    warped, splat_depth, splat_valid = warp.synthesize_view(
        image, depth, rotation, translation, max_depth=config.splat_max_depth
    )
    if config.fill_holes:
        warped = warp.fill_holes(warped, splat_valid)
    k = stretch.view_factor(key_k, size, sigma)
    use_stretch = size.small | size.large
    stretched = stretch.stretch_image(image, k)
    stretch_valid = stretch.stretch_depth(depth, k) > 0
    return Views(
        images=jnp.where(use_stretch, stretched, warped),
        valid=jnp.where(use_stretch, stretch_valid, splat_valid),
        rotation=jnp.where(use_stretch, stretch.stretch_transform(k), rotation),
        translation=jnp.where(use_stretch, jnp.zeros(3), translation),
        is_stretch=use_stretch,
        k=k,
        splat_depth=jnp.where(use_stretch, 0.0, splat_depth),
    )


# Neither small nor large: every view a pose warp. NumPy values, so importing makes no device array.
_RIGID = SceneSize(np.False_, np.False_)


def make_views(key: Array, image: Array, depth: Array, config: ViewConfig,
               rule: Optional[SceneSizeRule] = None, *, size: Optional[SceneSize] = None) -> Views:
    """``config.num_views`` synthetic views of one panorama (H, W, 3) with predicted depth (H, W).

    View i uses ``jax.random.split(key, num_views)[i]``, split again into (pose key, stretch
    key): the pose comes from ``warp.sample_relative_pose`` and the image from
    ``warp.synthesize_view``; for a small/large scene the view is ``stretch.stretch_image(image, k)``
    with ``k = stretch.view_factor(...)`` instead.

    Args:
      key: PRNG key.
      image: (H, W, 3) the image.
      depth: (H, W) its predicted range, used as given: pass it under ``stop_gradient`` when
        the views are targets.
      config: ``ViewConfig``.
      rule: Eq. 1's rule for stretch views; None makes every view a rigid pose warp (what a
        photometric loss needs: a stretch is not a camera motion).
      size: the image's ``stretch.scene_size(depth, rule)`` when the caller has it already.

    Returns:
      ``Views`` with a leading N axis.

    A batch — image (B, H, W, 3), depth (B, H, W) (and ``size`` with a leading B axis) — is
    vmapped: image b uses ``jax.random.split(key, B)[b]``, and every field gets a leading
    (B, N). Checked always (under jit too): ``config`` a ``ViewConfig`` with num_views >= 1,
    ``rule`` a ``SceneSizeRule`` or None, the shapes (``warp.synthesize_view``'s checks: image
    float, depth (H, W) of the image's size); eagerly only, depth finite and >= 0.
    """
    if not isinstance(config, ViewConfig):
        raise TypeError(f"make_views: config must be a ViewConfig, got {type(config).__name__}")
    if rule is not None and not isinstance(rule, SceneSizeRule):
        raise TypeError(f"make_views: rule must be a stretch.SceneSizeRule or None, got {type(rule).__name__}")
    if config.num_views < 1:
        raise ValueError(f"make_views needs num_views >= 1, got ViewConfig.num_views = {config.num_views}")
    if jnp.ndim(image) == 4:
        if jnp.ndim(depth) != 3 or jnp.shape(depth)[0] != jnp.shape(image)[0]:
            raise ValueError(f"make_views: a batch of images (B, H, W, 3) needs depth (B, H, W), got shapes "
                             f"{jnp.shape(image)} and {jnp.shape(depth)}")
        keys = jax.random.split(key, jnp.shape(image)[0])
        one = lambda k, im, d, sz: make_views(k, im, d, config, rule, size=sz)
        return jax.vmap(one)(keys, image, depth, size)
    if rule is None:
        size, sigma = _RIGID, 1.0
    else:
        size = stretch.scene_size(depth, rule) if size is None else size
        sigma = rule.sigma
    keys = jax.random.split(key, config.num_views)
    return jax.vmap(lambda k: _one_view(k, image, depth, size, sigma, config))(keys)
