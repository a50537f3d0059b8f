"""Every training objective of the method and its baselines, as pure unbatched functions.

The network is never called here except through a ``predict`` callable, so these losses
import and run without the model, the data or the experiment runner:

* ``predict(image (H, W, 3)) -> depth (H, W)``, or ``-> (depth, features)``; the losses
  that need only depth accept either form and use the first element. It must be a pure,
  traceable function (e.g. ``lambda im: model.apply(params, im)``); losses that call it
  several times batch the calls with ``jax.vmap``.
* ``depth`` arguments are the current network's prediction D̂ = F(I) on the image,
  computed (batched) by the caller; gradients flow through them unless a docstring says
  otherwise.

Notation: "‖a − b‖₂" is the *masked RMSE over the valid pixels of one panorama*,
``sqrt(mean_valid (a − b)²)``, exactly what the official code computes per image
(``((a - b)[valid] ** 2).mean().sqrt()``) — not a sum of squares. Batch with ``jax.vmap``
and average over the batch outside.

Equation numbers refer to the paper (Eqs. 1–3) and its supplementary (Eqs. 4–11). The
supplementary text was not available while writing this, so Eqs. 4–11 are implemented
from the cited methods; each docstring states the equation exactly as implemented, and what
is under stop-gradient and why.

Modules: ``common`` (checks, masked RMSE, the oracle ``gt_loss``), ``stretch`` (Eq. 1),
``chamfer`` (Eqs. 2–3, one entry with an options dataclass), ``consistency`` (Eqs. 4–7),
``domain`` (Eqs. 8–10). Import from the package: ``from pcal_jax import losses``.
"""

from pcal_jax.losses.chamfer import ChamferNormal, ChamferNormalOptions, chamfer_normal_loss
from pcal_jax.losses.common import gt_loss, masked_rmse
from pcal_jax.losses.consistency import drop_patches, flip_loss, mask_loss, photometric_loss, pseudo_label_loss
from pcal_jax.losses.domain import crdoco_loss, feature_consistency_loss, t2net_loss
from pcal_jax.losses.stretch import stretch_loss, stretch_targets

__all__ = [
    "masked_rmse",
    "stretch_targets",
    "stretch_loss",
    "ChamferNormalOptions",
    "ChamferNormal",
    "chamfer_normal_loss",
    "flip_loss",
    "drop_patches",
    "mask_loss",
    "photometric_loss",
    "pseudo_label_loss",
    "t2net_loss",
    "crdoco_loss",
    "feature_consistency_loss",
    "gt_loss",
]
