"""The method registry: ours and the eleven baselines, each one entry of data.

A ``Method`` says what it may update (``updates``), what a batch must carry for it
(``requires``), which BatchNorm mode it adapts in, its own hyper-parameters (``params``) and
its objective: a pure function of ``LossInputs`` returning ``(loss, logs)``.
``adapt.make_adapter`` turns any entry into one jit-compiled step. Adding a method is adding
an entry to ``METHODS``.

Every objective reduces over the batch with the batch's ``weights`` (0 for the padding of a
scene's last partial batch), so a padded sample never moves the parameters.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional

from pcal_jax.methods.base import LossInputs, Method, Objective, weighted_mean
from pcal_jax.methods.baselines import (BnStatsParams, ConsistencyParams, MaskParams, PseudoLabelParams, T2NetParams,
                                        crdoco_objective, feature_consistency_objective, flip_objective, gt_objective,
                                        mask_objective, photometric_objective, pseudo_label_objective, t2net_objective)
from pcal_jax.methods.ours import OursParams, ours_objective

__all__ = ["LossInputs", "Method", "Objective", "METHODS", "get_method", "weighted_mean"]

_SOURCE = ("source_images", "source_depths")

METHODS: Dict[str, Method] = {
    m.name: m
    for m in [
        Method("no_adaptation", "No Adaptation", "none", None, description="the source network as is"),
        Method("bn_stats", "Schneider et al.", "bn_stats", None, params=BnStatsParams(), bn_mode="train",
               description="replace BatchNorm running statistics with target statistics"),
        Method("tent", "Tent", "bn_affine", ours_objective, params=OursParams(),
               description="BatchNorm scale/bias trained on our objective"),
        Method("flip", "Flip Consistency", "all", flip_objective),
        Method("mask", "Mask Consistency", "all", mask_objective, params=MaskParams()),
        Method("photometric", "Photometric Consistency", "all", photometric_objective),
        Method("pseudo_label", "Pseudo Labelling", "all", pseudo_label_objective, params=PseudoLabelParams()),
        Method("t2net", "Vanilla T²Net", "all", t2net_objective, params=T2NetParams(), requires=_SOURCE),
        Method("crdoco", "CrDoCo", "all", crdoco_objective, params=ConsistencyParams(), requires=_SOURCE),
        Method("feature_consistency", "Feature Consistency", "all", feature_consistency_objective,
               params=ConsistencyParams(), requires=_SOURCE),
        Method("gt_training", "Ground-Truth Training", "all", gt_objective, requires=("depths",), oracle=True),
        Method("ours", "Ours", "all", ours_objective, params=OursParams(), description="stretch + Chamfer + normal losses"),
    ]
}


def get_method(name: str, params: Optional[Mapping[str, Any]] = None) -> Method:
    """The registry entry ``name``, with ``params`` (dotted name -> value) overriding its
    hyper-parameters; a clear error lists the valid ids."""
    if name not in METHODS:
        raise KeyError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    return METHODS[name].with_params(params or {})
