"""What one ``--preset`` measures, and the network work each method cannot avoid."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Tuple

from experiments.bench import lib
from experiments.configs import ALL_METHODS

SECTIONS = ("step", "compile", "knn", "scaling", "devices", "subsample", "adapt", "xla", "torch", "vs_torch", "maxpool",
            "ynn", "remat")
DEFAULT_SECTIONS = ("step", "knn")  # the blocks BENCHMARKS.md carries at the default preset


@dataclasses.dataclass(frozen=True)
class BenchPreset:
    """What one ``--preset`` measures.

    model: a ``pcal_jax.model.MODEL_PRESETS`` name (its resolution is the panorama size).
    adapt: the adaptation config of the steps (batch, N_aug, M, kNN chunk; read via ``lib.knobs``).
    repeats: timed calls per measurement (the median is reported; the first call after the
      compile is never timed).
    methods: default ``--methods`` of the step section.
    knn_points / knn_clouds: points per cloud of the knn section, and clouds per call.
    subsample_points: M of the subsample and adapt sections.
    scaling_batches / scaling_views: the (B, N_aug) lines of the scaling section.
    devices: device counts of the devices section.
    network_batches: batch sizes of the xla section.
    torch_batches: batch sizes of the torch section.
    step_compiler_options: XLA options of the steps and of the network-alone programs they are
      compared with, as (name, value) pairs; None: the project's defaults
      (``lib.step_compiler_options()``); empty: XLA's own defaults. The paper preset adds the
      memory-minimising scheduler (same values, less XLA temp: BENCHMARKS.md).
    """

    name: str
    model: str
    adapt: Any
    repeats: int
    methods: Tuple[str, ...]
    knn_points: Tuple[int, ...]
    knn_clouds: int
    subsample_points: Tuple[int, ...]
    scaling_batches: Tuple[int, ...]
    scaling_views: Tuple[int, ...]
    devices: Tuple[int, ...]
    network_batches: Tuple[int, ...]
    torch_batches: Tuple[int, ...]
    timeout_s: int
    step_compiler_options: Optional[Tuple[Tuple[str, str], ...]] = None
    per_loss_step: bool = False  # also time ours with a view per loss (views.per_loss), the official work
    # Also time ours in mixed precision (network_dtype="bfloat16"), beside its network alone in bfloat16.
    mixed_precision_step: bool = False


def bench_presets() -> Dict[str, BenchPreset]:
    # The paper setting: batch 4, M = 4096 points per cloud, one synthetic view shared by
    # Chamfer and normal, and beside it the official step's work: one view per loss (2 per image).
    paper_adapt = lib.with_knobs(lib.preset_config("paper"), num_views=1, views_per_loss=False)
    return {
        "smoke": BenchPreset("smoke", "smoke", lib.preset_config("smoke"), repeats=2, methods=("ours", "flip"),
                             knn_points=(64, 128), knn_clouds=2, subsample_points=(64, 128),
                             scaling_batches=(1, 2), scaling_views=(1, 2), devices=(1, 2),
                             network_batches=(2,), torch_batches=(2,), timeout_s=600),
        "default": BenchPreset("default", "default", lib.preset_config("default"), repeats=5, methods=ALL_METHODS,
                               knn_points=(1024, 2048, 4096, 8192, 16384), knn_clouds=10,
                               subsample_points=(256, 1024, 4096),
                               scaling_batches=(1, 2, 4), scaling_views=(2, 5, 10), devices=(1, 2),
                               network_batches=(4, 40), torch_batches=(4, 40), timeout_s=1200,
                               mixed_precision_step=True),
        "paper": BenchPreset("paper", "paper", paper_adapt, repeats=2, methods=("ours",),
                             knn_points=(1024, 4096, 16384), knn_clouds=4,
                             subsample_points=(1024, 4096, 16384),
                             scaling_batches=(1, 4), scaling_views=(1,), devices=(1, 2),
                             network_batches=(1,), torch_batches=(1, 4), timeout_s=3600,
                             step_compiler_options=tuple(lib.step_compiler_options(memory_optimized=True).items()),
                             per_loss_step=True),
    }


def task_preset(task) -> BenchPreset:
    """The preset a child task names."""
    return bench_presets()[task["preset"]]


def task_repeats(task, preset: BenchPreset, *, fewer: bool = False) -> int:
    """Timed calls of a task: its own ``repeats``, else the preset's (halved, at least 2, if ``fewer``)."""
    return int(task.get("repeats", max(2, preset.repeats // 2) if fewer else preset.repeats))


def task_config(preset: BenchPreset, task):
    """The preset's adaptation config with the task's ``overrides`` (flat ``lib.Knobs`` names)."""
    return lib.with_knobs(preset.adapt, **task.get("overrides", {}))


# Network work each method cannot avoid, per step: (kind, batch) with kind "fwdbwd" (forward
# and backward w.r.t. the parameters), "fwdbwd_bn" (the same w.r.t. BatchNorm's affine
# parameters only, tent's: no kernel gradients), "fwd" (forward of the network being adapted, no
# gradient), "ref" (forward of the frozen reference network) or "fwd_train" (train-mode
# BatchNorm forward). Read off methods.py: a forward whose output only feeds a
# stop-gradient (targets, view synthesis) needs no backward; ours and tent differentiate
# both the image and the view predictions; the reference runs on 2 stretches per image.
def required_work(method: str, b: int, n: int, *, pseudo_label_rotations: int = 4,
                  stretch_taken: bool = True) -> List[Tuple[str, int]]:
    """[(kind, batch), ...] of the network evaluations ``method``'s step needs at batch b, N_aug n.

    ``stretch_taken=False``: a batch with no small or large scene, where ours/tent skip the
    stretch loss's reference forwards (``methods.ours_objective``'s cond).
    """
    table = {
        "no_adaptation": [],
        "bn_stats": [("fwd_train", b)],
        "ours": [("fwdbwd", b), ("fwdbwd", b * n), ("ref", 2 * b)],
        "tent": [("fwdbwd_bn", b), ("fwdbwd_bn", b * n), ("ref", 2 * b)],
        "flip": [("fwdbwd", b), ("fwdbwd", b)],
        "mask": [("fwd", b), ("fwdbwd", b)],
        "photometric": [("fwd", b), ("fwdbwd", b * n)],
        "pseudo_label": [("fwdbwd", b), ("fwd", b * (pseudo_label_rotations - 1))],
        "t2net": [("fwdbwd", b), ("fwdbwd", b)],
        "crdoco": [("fwdbwd", b), ("fwdbwd", 2 * b)],
        "feature_consistency": [("fwdbwd", b), ("fwdbwd", 2 * b)],
        "gt_training": [("fwdbwd", b)],
    }
    if method not in table:
        raise KeyError(f"no required-work entry for method {method!r}")
    if method in ("ours", "tent") and not stretch_taken:
        return [(kind, nb) for kind, nb in table[method] if kind != "ref"]
    return table[method]


def augmented_samples(method: str, b: int, n: int) -> int:
    """Samples one step evaluates: B·(1 + N_aug) for the view-based methods, else B."""
    return b * (1 + n) if method in ("ours", "tent", "photometric") else b
