"""Pretrain the source depth network on the embedded benchmark's source domain.

    python -m experiments.pretrain --preset {smoke,default,paper} [--out DIR] [--steps N] [--ship]

``main`` only parses flags; ``train(config, workdir)`` does the work and is what the tests
and the sweep call. The run:

* trains the UNet (``pcal_jax.model``) on ``source_train`` with an L1 loss on the valid
  ground-truth pixels, AdamW, linear warm-up then cosine decay, gradient clipping;
* augments every sample in-graph with a random yaw (``jnp.roll`` by a random column count —
  exact for an equirectangular panorama), a random horizontal flip (``sphere.flip``) and,
  with probability ``color_augment_prob``, a colour jitter (brightness, contrast,
  saturation, per-channel gain, each ±``color_jitter``) — the usual recipe of 360° depth
  networks (UniFuse/Pano3D-style ColorJitter). Without it the source network learns one
  palette and every target style is an appearance shift first (docs/decisions.md);
* validates on ``source_val`` every ``eval_every`` steps, and writes, atomically, the model
  checkpoint (``pcal_jax.checkpoint``) and the full training state (resumable: a run that
  is killed continues from its last checkpoint and ends bit-identical to an uninterrupted
  one, because batches and keys are functions of (seed, step));
* finally prints and saves the *no-adaptation* metrics table on ``source_val`` and on every
  shift of ``pcal_jax.shifts.SHIFTS`` (which covers the target, large and small splits).

Why L1 (DESIGN.md leaves L1 or BerHu open): MAE is the headline metric of the paper's
tables, and L1 optimises it directly; its gradient does not depend on a batch statistic
(BerHu's threshold ``c = 0.2 · max |error|`` moves with the worst pixel of the batch, so
one depth edge changes the loss of every other pixel); and it is robust to the unavoidable
errors at occlusion boundaries. BerHu is available as ``loss="berhu"``.

Outputs in ``--out`` (default ``results/pretrain/<preset>``): ``source_<preset>.msgpack`` +
``.json`` (weights; model config, data config hash, training config, content hash, metrics
table), ``metrics.md`` / ``metrics.json``, ``history.jsonl``, ``state.msgpack`` (resume).
``--ship`` also writes the checkpoint to ``pcal_jax/assets/`` (the sweep's source model).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, NamedTuple, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from tqdm.auto import tqdm

from experiments import REPO_ROOT, enable_compilation_cache
from pcal_jax import checkpoint as ckpt_lib
from pcal_jax import io, sphere, validate
from pcal_jax.adapt import apply_network, step_compiler_options
from pcal_jax.config import NETWORK_DTYPES, stable_identity
from pcal_jax.data import DATA_PRESETS, load_splits, source_data_hash
from pcal_jax.data.real import load_real_dataset
from pcal_jax.metrics import aggregate, batch_depth_metrics, format_table
from pcal_jax.model import MODEL_PRESETS, ModelConfig, UNet, init_variables, make_model
from pcal_jax.shifts import SHIFTS, apply_shift

__all__ = [
    "TrainConfig",
    "PRETRAIN_PRESETS",
    "TrainState",
    "depth_loss",
    "augment",
    "color_jitter",
    "train",
    "evaluate",
    "no_adaptation_table",
    "checkpoint_metadata",
    "ensure_source_checkpoint",
    "main",
]



@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a pretraining run (its hash names the checkpoint's origin).

    Attributes:
      model, data: preset names in ``MODEL_PRESETS`` / ``pcal_jax.data.DATA_PRESETS``.
      steps, batch_size: optimisation steps and images per step.
      learning_rate, warmup_steps, end_lr_fraction: linear warm-up to ``learning_rate``,
        then cosine decay to ``learning_rate * end_lr_fraction`` at ``steps``.
      weight_decay: AdamW decoupled decay, on conv kernels only (not biases, not BN).
      grad_clip: global gradient-norm clip.
      loss: ``"l1"`` or ``"berhu"`` on the valid (gt > 0) pixels.
      yaw_augment, flip_augment: random yaw roll / horizontal flip per sample.
      color_augment_prob, color_jitter: probability of a colour jitter per sample, and its
        strength (factors drawn in [1 − j, 1 + j]; see ``color_jitter``).
      eval_every: validate + checkpoint every this many steps (and at the end).
      log_every: training-loss records in the history every this many steps.
      eval_batch_size: images per evaluation call.
      seed: initialisation, batch order and augmentation.
      shift_seed: seed of the shifts' randomness in the final table.
      network_dtype: ``"float32"`` or ``"bfloat16"`` (mixed precision, the adaptation step's
        ``AdaptConfig.network_dtype``: float32 weights, optimiser and loss).
    """

    model: str = "default"
    data: str = "default"
    steps: int = 3000
    batch_size: int = 8
    learning_rate: float = 2e-3
    warmup_steps: int = 100
    end_lr_fraction: float = 0.02
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    loss: str = "l1"
    yaw_augment: bool = True
    flip_augment: bool = True
    color_augment_prob: float = 0.8
    color_jitter: float = 0.3
    eval_every: int = 400
    log_every: int = 50
    eval_batch_size: int = 16
    seed: int = 0
    shift_seed: int = 0
    network_dtype: str = "float32"

    def __post_init__(self):
        validate.one_of("TrainConfig.network_dtype", self.network_dtype, NETWORK_DTYPES)
        validate.one_of("TrainConfig.model", self.model, tuple(sorted(MODEL_PRESETS)))
        validate.one_of("TrainConfig.loss", self.loss, ("l1", "berhu"))
        for name in ("steps", "batch_size", "eval_every", "log_every", "eval_batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.color_augment_prob <= 1.0 or not 0.0 <= self.color_jitter < 1.0:
            raise ValueError("TrainConfig.color_augment_prob must lie in [0, 1] and color_jitter in [0, 1), got "
                             f"{self.color_augment_prob}, {self.color_jitter}")
        if self.warmup_steps < 0 or self.warmup_steps >= self.steps:
            raise ValueError(f"TrainConfig.warmup_steps must be in [0, steps), got {self.warmup_steps}")


PRETRAIN_PRESETS: Mapping[str, TrainConfig] = {
    # Seconds: the tests' and a quick check's run on the smoke data (32 x 64).
    "smoke": TrainConfig(model="smoke", data="smoke", steps=60, batch_size=4, learning_rate=5e-3,
                         warmup_steps=5, eval_every=30, log_every=10, eval_batch_size=8),
    # The sweep's source model: 64 x 128, ~1000 source panoramas, ~20 min on the 2-core CPU.
    "default": TrainConfig(),
    # Paper width at 256 x 512: days on this CPU; for a machine with an accelerator.
    "paper": TrainConfig(model="paper", data="paper", steps=40000, batch_size=8, learning_rate=1e-3,
                         warmup_steps=1000, eval_every=2000, log_every=100, eval_batch_size=8),
}


class TrainState(NamedTuple):
    """The whole optimisation state (a pytree; serialised for resuming)."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any


# --------------------------------------------------------------------------- pure pieces


def depth_loss(pred: jax.Array, gt: jax.Array, *, kind: str = "l1") -> jax.Array:
    """Mean loss over the valid (gt > 0) pixels of a batch (B, H, W) -> scalar.

    ``"berhu"``: |e| below c = 0.2 · max |e| (max over the batch's valid pixels, not
    differentiated), (e² + c²) / 2c above.
    """
    valid = gt > 0
    err = jnp.abs(pred - gt)
    if kind == "l1":
        per_pixel = err
    elif kind == "berhu":
        c = jax.lax.stop_gradient(0.2 * jnp.max(jnp.where(valid, err, 0.0)))
        c = jnp.maximum(c, 1e-6)  # a perfect batch: no division by 0
        per_pixel = jnp.where(err <= c, err, (err * err + c * c) / (2.0 * c))
    else:
        raise ValueError(f"unknown loss {kind!r}; expected 'l1' or 'berhu'")
    count = jnp.maximum(jnp.sum(valid), 1).astype(jnp.float32)
    return jnp.sum(jnp.where(valid, per_pixel, 0.0)) / count


def augment(image: jax.Array, depth: jax.Array, key: jax.Array, *, yaw: bool = True, flip: bool = True):
    """Random yaw + horizontal flip of one panorama: (H, W, 3), (H, W) -> same shapes.

    A yaw by a whole number of columns is a ``jnp.roll`` along x (exact for an
    equirectangular panorama: no resampling); a mirror is ``sphere.flip``. Depth is range,
    invariant under both.
    """
    k_yaw, k_flip = jax.random.split(key)
    if yaw:
        shift = jax.random.randint(k_yaw, (), 0, image.shape[1])
        image, depth = jnp.roll(image, shift, axis=1), jnp.roll(depth, shift, axis=1)
    if flip:
        do = jax.random.bernoulli(k_flip)
        image = jnp.where(do, sphere.flip(image), image)
        depth = jnp.where(do, sphere.flip(depth), depth)
    return image, depth


def color_jitter(image: jax.Array, key: jax.Array, strength: float) -> jax.Array:
    """Random brightness, contrast, saturation and per-channel gain of one image (H, W, 3) in [0, 1].

    Each factor is drawn uniformly in [1 − strength, 1 + strength] (three independent
    gains); contrast and saturation scale the distance to the image's / pixel's grey level
    (Rec. 601 luma). Output clipped to [0, 1]. Geometry-free, so depth is unchanged.
    """
    k_b, k_c, k_s, k_g = jax.random.split(key, 4)
    lo, hi = 1.0 - strength, 1.0 + strength
    luma = jnp.asarray([0.299, 0.587, 0.114], image.dtype)
    x = image * jax.random.uniform(k_b, (), minval=lo, maxval=hi)
    grey = jnp.mean(x @ luma)
    x = grey + (x - grey) * jax.random.uniform(k_c, (), minval=lo, maxval=hi)
    pixel_grey = (x @ luma)[..., None]
    x = pixel_grey + (x - pixel_grey) * jax.random.uniform(k_s, (), minval=lo, maxval=hi)
    x = x * jax.random.uniform(k_g, (3,), minval=lo, maxval=hi)
    return jnp.clip(x, 0.0, 1.0)


def _decay_mask(params):
    # Weight decay on conv kernels only (rank 4); biases and BatchNorm affine stay undecayed.
    return jax.tree_util.tree_map(lambda x: x.ndim == 4, params)


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Gradient clipping + AdamW with warm-up/cosine schedule, as ``config`` says."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=config.learning_rate, warmup_steps=config.warmup_steps,
        decay_steps=config.steps, end_value=config.learning_rate * config.end_lr_fraction)
    return optax.chain(
        optax.clip_by_global_norm(config.grad_clip),
        optax.adamw(schedule, weight_decay=config.weight_decay, mask=_decay_mask),
    )


@functools.lru_cache(maxsize=8)
def _train_step_fn(model_config: ModelConfig, config: TrainConfig):
    """The jitted train step, cached per configuration so repeated runs reuse its compile."""
    model = UNet(model_config)
    optimizer = make_optimizer(config)

    def step(state: TrainState, images, depths, indices, key):
        keys = jax.random.split(jax.random.fold_in(key, state.step), indices.shape[0])
        batch_images, batch_depths = jax.vmap(
            functools.partial(augment, yaw=config.yaw_augment, flip=config.flip_augment)
        )(images[indices], depths[indices], keys)
        if config.color_augment_prob > 0:
            color_keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, 1)))(keys)
            jittered = jax.vmap(lambda im, k: color_jitter(im, k, config.color_jitter))(batch_images, color_keys[:, 0])
            apply = jax.vmap(lambda k: jax.random.bernoulli(k, config.color_augment_prob))(color_keys[:, 1])
            batch_images = jnp.where(apply[:, None, None, None], jittered, batch_images)

        def loss_fn(params):
            pred, updates = apply_network(model, {"params": params, "batch_stats": state.batch_stats}, batch_images,
                                          dtype=config.network_dtype, train=True, mutable=["batch_stats"])
            return depth_loss(pred, batch_depths, kind=config.loss), updates["batch_stats"]

        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new_state = TrainState(state.step + 1, params, batch_stats, opt_state)
        return new_state, {"loss": loss, "grad_norm": optax.tree.norm(grads)}

    return jax.jit(step, donate_argnums=0, compiler_options=step_compiler_options() or None)


@functools.lru_cache(maxsize=8)
def _predict_fn(model_config: ModelConfig):
    model = UNet(model_config)

    def predict(variables, images, gts):
        pred = model.apply(variables, images, train=False)
        return batch_depth_metrics(pred, gts)

    return jax.jit(predict)


def evaluate(model_config: ModelConfig, variables, images: np.ndarray, depths: np.ndarray, *,
             batch_size: int = 16) -> Dict[str, float]:
    """No-adaptation metrics of ``variables`` on (N, H, W, 3) images with (N, H, W) ground truth.

    Per-image metrics (``pcal_jax.metrics``), averaged over images. Batches are padded to
    ``batch_size`` (so one compile serves every split of a size) and the padding dropped.
    """
    n = len(images)
    if n == 0:
        raise ValueError("evaluate needs at least one image")
    predict = _predict_fn(model_config)
    per_image = []
    for start in range(0, n, batch_size):
        chunk_images = images[start:start + batch_size]
        chunk_depths = depths[start:start + batch_size]
        real = len(chunk_images)
        if real < batch_size:  # pad with copies of the first image; their metrics are dropped
            pad = batch_size - real
            chunk_images = np.concatenate([chunk_images, np.repeat(chunk_images[:1], pad, 0)])
            chunk_depths = np.concatenate([chunk_depths, np.repeat(chunk_depths[:1], pad, 0)])
        metrics = predict(variables, jnp.asarray(chunk_images), jnp.asarray(chunk_depths))
        per_image.append({k: np.asarray(v)[:real] for k, v in metrics.items()})
    return aggregate(per_image)


def no_adaptation_table(model_config: ModelConfig, variables, splits: Mapping[str, Any], *, seed: int = 0,
                        batch_size: int = 16) -> Dict[str, Dict[str, float]]:
    """Rows: ``source_val`` and every shift of ``SHIFTS`` (dataset_shift = target,
    large_scene = large, small_scene = small, the photometric and rotation shifts on target)."""
    rows = {"source_val": evaluate(model_config, variables, splits["source_val"].images, splits["source_val"].depths,
                                   batch_size=batch_size)}
    for name in SHIFTS:
        shifted = apply_shift(name, splits, seed=seed)
        rows[name] = evaluate(model_config, variables, shifted.images, shifted.depths, batch_size=batch_size)
    return rows


# --------------------------------------------------------------------------- training loop


def _batch_indices(n: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    # Epoch-wise shuffling as a pure function of (seed, step): resuming at any step draws
    # exactly the batches an uninterrupted run would (host NumPy, outside jit).
    per_epoch = n // batch_size
    epoch, position = divmod(step, per_epoch)
    order = np.random.default_rng([seed, epoch]).permutation(n)
    return order[position * batch_size:(position + 1) * batch_size].astype(np.int32)


def _train_config_hash(config: TrainConfig) -> str:
    # stable_identity: network_dtype at float32 hashes as before it existed (the shipped network).
    return io.config_hash(stable_identity(dataclasses.asdict(config)))


def _read_history(path: Path, up_to_step: int) -> List[dict]:
    if not path.exists():
        return []
    history = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn last line of a killed run (io.append_line)
        if record.get("step", 0) <= up_to_step:
            history.append(record)
    return history


def _save_state(workdir: Path, state: TrainState, config: TrainConfig) -> None:
    payload = serialization.to_bytes(jax.device_get(state))
    io.atomic_write_bytes(workdir / "state.msgpack", payload)
    io.atomic_write_json(workdir / "state.json", {
        "step": int(state.step), "train_config_hash": _train_config_hash(config),
        "train_config": dataclasses.asdict(config), "content_sha256": io.sha256_bytes(payload)})


def _try_resume(workdir: Path, fresh: TrainState, config: TrainConfig) -> TrainState | None:
    meta_file, state_file = workdir / "state.json", workdir / "state.msgpack"
    if not (meta_file.exists() and state_file.exists()):
        return None
    meta = json.loads(meta_file.read_text())
    data = state_file.read_bytes()
    if meta.get("train_config_hash") != _train_config_hash(config) or meta.get("content_sha256") != io.sha256_bytes(data):
        return None  # another configuration's state, or a torn pair: start over
    return serialization.from_bytes(fresh, data)


def train(config: TrainConfig, workdir: str | Path, *, splits: Mapping[str, Any] | None = None,
          progress: bool = True, resume: bool = True,
          stop_at: int | None = None) -> Tuple[Dict[str, Any], List[dict]]:
    """Pretrain on ``source_train``, validating on ``source_val``.

    Args:
      config: the run.
      workdir: where the resumable state, the latest checkpoint and ``history.jsonl`` go.
      splits: ``{"source_train": Split, "source_val": Split, ...}``; default
        ``load_splits(DATA_PRESETS[config.data])`` (cached on disk).
      progress: show a tqdm bar.
      resume: continue from ``workdir``'s state when it belongs to the same config.
      stop_at: stop after this step (state saved), to split a long run across processes;
        calling again with the same config resumes.

    Returns:
      ``(variables, history)``: the final ``{"params", "batch_stats"}`` and the list of
      records ``{"kind": "train" | "eval", "step", ...}``.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if splits is None:
        splits = load_splits(DATA_PRESETS[config.data], splits=("source_train", "source_val"), progress=progress)
    for needed in ("source_train", "source_val"):
        if needed not in splits:
            raise KeyError(f"train needs the {needed!r} split; got {sorted(splits)}")
    source, val = splits["source_train"], splits["source_val"]
    if len(source) < config.batch_size:
        raise ValueError(f"source_train has {len(source)} images, fewer than batch_size {config.batch_size}")
    model_config = MODEL_PRESETS[config.model]
    multiple = model_config.size_multiple
    if source.images.shape[1] % multiple or source.images.shape[2] % multiple:
        raise ValueError(f"images {source.images.shape[1:3]} not divisible by {multiple} for model preset {config.model!r}")

    model = make_model(model_config)
    variables = init_variables(model, jax.random.key(config.seed))
    optimizer = make_optimizer(config)
    state = TrainState(jnp.asarray(0, jnp.int32), variables["params"], variables["batch_stats"],
                       optimizer.init(variables["params"]))
    history_file = workdir / "history.jsonl"
    restored = _try_resume(workdir, state, config) if resume else None
    if restored is not None:
        state = restored
        history = _read_history(history_file, int(state.step))
    else:
        history = []
    # Rewrite the history so that it holds exactly the records up to the state's step.
    io.atomic_write_text(history_file, "".join(json.dumps(r) + "\n" for r in history))
    io.atomic_write_json(workdir / "train_config.json", dataclasses.asdict(config))

    step_fn = _train_step_fn(model_config, config)
    images, depths = jnp.asarray(source.images), jnp.asarray(source.depths)
    base_key = jax.random.key(config.seed + 1)
    start = int(state.step)
    losses: List[float] = []
    t0 = time.time()
    bar = tqdm(total=config.steps, initial=start, desc=f"pretrain {config.model}", unit="step", disable=not progress)

    def record(entry):
        history.append(entry)
        io.append_line(history_file, json.dumps(entry))

    end = config.steps if stop_at is None else max(start, min(int(stop_at), config.steps))
    for step in range(start, end):
        indices = jnp.asarray(_batch_indices(len(source), config.batch_size, config.seed, step))
        state, logs = step_fn(state, images, depths, indices, base_key)
        losses.append(float(logs["loss"]))
        if not np.isfinite(losses[-1]):
            raise FloatingPointError(f"non-finite training loss at step {step}: {losses[-1]}")
        done = step + 1
        bar.update(1)
        if done % config.log_every == 0 or done == config.steps:
            record({"kind": "train", "step": done, "loss": float(np.mean(losses)),
                    "grad_norm": float(logs["grad_norm"]), "elapsed_s": time.time() - t0})
            bar.set_postfix(loss=f"{np.mean(losses):.3f}")
            losses = []
        if done % config.eval_every == 0 or done == config.steps:
            current = {"params": state.params, "batch_stats": state.batch_stats}
            metrics = evaluate(model_config, current, val.images, val.depths, batch_size=config.eval_batch_size)
            record({"kind": "eval", "step": done, "split": "source_val", **metrics, "elapsed_s": time.time() - t0})
            bar.write(f"step {done}: source_val MAE {metrics['MAE']:.3f} AbsRel {metrics['AbsRel']:.3f} "
                      f"delta1 {metrics['delta1']:.3f}")
            ckpt_lib.save_checkpoint(workdir / "latest.msgpack", current, model_config,
                                     metadata={"step": done, "train_config": dataclasses.asdict(config),
                                               "source_val": metrics})
            _save_state(workdir, state, config)
        elif done == end:
            _save_state(workdir, state, config)  # stopping early: keep the state to resume from
    bar.close()
    return {"params": state.params, "batch_stats": state.batch_stats}, history


# --------------------------------------------------------------------------- checkpoints for the sweep


def checkpoint_metadata(config: TrainConfig) -> Dict[str, Any]:
    """The fields that say which run a source checkpoint came from (compared by the sweep).

    The data part is the source splits' identity only (``source_data_hash``: the source fields
    and ``SOURCE_DATA_VERSION``): the network never sees the targets, so changing them keeps it.
    """
    data_config = DATA_PRESETS[config.data]
    return {
        "preset_model": config.model,
        "data_config": io.as_json(dataclasses.asdict(data_config)),  # as the file gives it back
        "source_data_hash": source_data_hash(data_config),
        "train_config": dataclasses.asdict(config),
        "train_config_hash": _train_config_hash(config),
    }


def _matches(meta: Mapping[str, Any], config: TrainConfig) -> bool:
    expected = checkpoint_metadata(config)
    model_config = MODEL_PRESETS[config.model]
    return (meta.get("source_data_hash") == expected["source_data_hash"]
            and meta.get("train_config_hash") == expected["train_config_hash"]
            and meta.get("model_config") == model_config.to_dict())


def ensure_source_checkpoint(preset: str = "default", *, out_dir: str | Path | None = None, progress: bool = True,
                             config: TrainConfig | None = None) -> ckpt_lib.Checkpoint:
    """The source checkpoint of a pretraining preset: shipped, previously trained, or trained now.

    Looks at ``pcal_jax/assets/source_<preset>.msgpack``, then ``<out_dir>/source_<preset>.msgpack``
    (default ``results/pretrain/<preset>``); loads the first whose metadata matches the
    current model, data and training configs (and whose hash verifies); otherwise runs the
    pretraining into ``out_dir`` and loads its result. A stale or corrupt file is never used.
    """
    config = PRETRAIN_PRESETS[preset] if config is None else config
    out_dir = Path(out_dir) if out_dir is not None else REPO_ROOT / "results" / "pretrain" / preset
    candidates = [ckpt_lib.assets_dir() / f"source_{preset}.msgpack", out_dir / f"source_{preset}.msgpack"]

    def matching():
        for path in candidates:
            try:
                if _matches(ckpt_lib.read_metadata(path), config):
                    return ckpt_lib.load_checkpoint(path, config=MODEL_PRESETS[config.model])
            except (FileNotFoundError, io.CorruptFileError, ckpt_lib.ArchitectureMismatchError):
                continue
        return None

    found = matching()
    if found is not None:
        return found
    # One process trains; another asking at the same time waits, then loads its result.
    with io.file_lock(out_dir / ".train.lock"):
        found = matching()
        if found is None:
            run(config, out_dir, preset=preset, progress=progress)
            found = ckpt_lib.load_checkpoint(out_dir / f"source_{preset}.msgpack", config=MODEL_PRESETS[config.model])
    return found


def run(config: TrainConfig, out_dir: str | Path, *, preset: str, progress: bool = True,
        ship: bool = False) -> Dict[str, Any]:
    """Train, build the no-adaptation table, write checkpoint + metadata + table; returns the metadata."""
    out_dir = Path(out_dir)
    t_data = time.time()
    splits = load_splits(DATA_PRESETS[config.data], progress=progress)
    data_s = time.time() - t_data
    t_train = time.time()
    variables, history = train(config, out_dir, splits=splits, progress=progress)
    train_s = time.time() - t_train
    t_eval = time.time()
    model_config = MODEL_PRESETS[config.model]
    table, ratios = _table_and_ratios(model_config, variables, splits, config)
    eval_s = time.time() - t_eval
    text = format_table(table, reference="source_val")
    print(text)
    meta = {
        **checkpoint_metadata(config),
        "preset": preset,
        "metrics": table,
        "mae_ratio_to_source_val": ratios,
        "timing_s": {"data": data_s, "train": train_s, "table": eval_s, "total": time.time() - t_data},
        "final_train_loss": next((r["loss"] for r in reversed(history) if r["kind"] == "train"), None),
        "reproduce": f"python -m experiments.pretrain --preset {preset}" + (" --ship" if ship else ""),
        "jax_version": jax.__version__,
    }
    targets = [out_dir / f"source_{preset}.msgpack"]
    if ship:
        targets.append(ckpt_lib.assets_dir() / f"source_{preset}.msgpack")
    written = None
    for path in targets:
        written = ckpt_lib.save_checkpoint(path, variables, model_config, metadata=meta)
        print(f"wrote {path} ({written['size_bytes'] / 1e6:.2f} MB, sha256 {written['content_sha256'][:12]})")
    io.atomic_write_text(out_dir / "metrics.md", f"No-adaptation metrics, preset {preset}\n\n```\n{text}\n```\n")
    io.atomic_write_json(out_dir / "metrics.json", {"metrics": table, "mae_ratio_to_source_val": ratios})
    return written


def _table_and_ratios(model_config: ModelConfig, variables, splits, config: TrainConfig):
    """The no-adaptation table of a checkpoint's metadata and each row's MAE over source_val's."""
    table = no_adaptation_table(model_config, variables, splits, seed=config.shift_seed,
                                batch_size=config.eval_batch_size)
    return table, {name: row["MAE"] / table["source_val"]["MAE"] for name, row in table.items()}


def refresh_table(preset: str, path: str | Path | None = None, *, progress: bool = True) -> Dict[str, Any]:
    """Recompute a checkpoint's no-adaptation table on the current target splits, in place.

    For a retargeted benchmark (``DATA_VERSION`` bumped, the source untouched): the network
    stays valid (its key is the source's, ``source_data_hash``) but the table in its metadata
    was measured on the old targets. Refuses a checkpoint whose source or training config is
    not the current one (retrain it instead). The weights are not touched.
    """
    config = PRETRAIN_PRESETS[preset]
    path = Path(path) if path is not None else ckpt_lib.assets_dir() / f"source_{preset}.msgpack"
    meta = ckpt_lib.read_metadata(path)
    if not _matches(meta, config):
        raise SystemExit(f"error: {path} was not trained on the current source data and config of preset "
                         f"{preset!r}; retrain it (python -m experiments.pretrain --preset {preset} --ship)")
    checkpoint = ckpt_lib.load_checkpoint(path, config=MODEL_PRESETS[config.model])
    table, ratios = _table_and_ratios(checkpoint.config, checkpoint.variables,
                                      load_splits(DATA_PRESETS[config.data], progress=progress), config)
    print(format_table(table, reference="source_val"))
    meta.update(checkpoint_metadata(config), metrics=table, mae_ratio_to_source_val=ratios,
                table_refreshed=f"python -m experiments.pretrain --preset {preset} --refresh-table")
    io.atomic_write_json(ckpt_lib.metadata_path(path), meta)
    return meta


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Flags -> namespace with ``preset``, ``config`` (TrainConfig), ``out``, ``ship``, ``progress``."""
    parser = argparse.ArgumentParser(prog="python -m experiments.pretrain", description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", choices=sorted(PRETRAIN_PRESETS), default="default")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default results/pretrain/<preset>)")
    parser.add_argument("--steps", type=int, default=None, help="override the preset's number of steps")
    parser.add_argument("--ship", action="store_true", help="also write the checkpoint to pcal_jax/assets/")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--refresh-table", action="store_true",
                        help="recompute the shipped checkpoint's no-adaptation table on the current targets "
                             "(after a retarget; the weights are kept)")
    parser.add_argument("--weights", type=Path, default=None,
                        help="evaluate this checkpoint (e.g. imported Pano3D weights) instead of training")
    parser.add_argument("--dataset", default="embedded", choices=("embedded", "stanford", "omniscenes"),
                        help="with --weights: the data the no-adaptation table is computed on")
    parser.add_argument("--data-root", type=Path, default=None, help="folder holding stanford/ or omniscenes/")
    parser.add_argument("--split", dest="data_split", default=None, help="OmniScenes capture split / Stanford area")
    args = parser.parse_args(argv)
    if args.dataset != "embedded" and (args.weights is None or args.data_root is None):
        parser.error("--dataset stanford|omniscenes evaluates a checkpoint: give --weights and --data-root")
    config = PRETRAIN_PRESETS[args.preset]
    if args.steps is not None:
        overrides = {"steps": args.steps}
        if config.warmup_steps >= args.steps:
            overrides["warmup_steps"] = max(0, args.steps // 10)
        config = dataclasses.replace(config, **overrides)
    args.config = config
    args.out = args.out if args.out is not None else REPO_ROOT / "results" / "pretrain" / args.preset
    args.progress = not args.no_progress
    return args


def evaluate_checkpoint(weights: Path, out_dir: Path, *, preset: str, dataset: str = "embedded",
                        data_root: Path | None = None, data_split: str | None = None,
                        progress: bool = True) -> Dict[str, Dict[str, float]]:
    """The no-adaptation table of an existing checkpoint on the embedded or a real data set.

    For real data the rows are the shifts of ``SHIFTS`` applied to its target/large/small
    rooms (no source_val row: there is no in-domain split); written to ``out_dir/metrics.*``.
    """
    checkpoint = ckpt_lib.load_checkpoint(weights)
    data_config = DATA_PRESETS[PRETRAIN_PRESETS[preset].data]
    if dataset == "embedded":
        table = no_adaptation_table(checkpoint.config, checkpoint.variables, load_splits(data_config, progress=progress))
        reference = "source_val"
    else:
        splits = load_real_dataset(dataset, data_root, height=data_config.height, width=data_config.width,
                                   split=data_split, progress=progress)
        table = {}
        for name in SHIFTS:
            shifted = apply_shift(name, splits, seed=0)
            table[name] = evaluate(checkpoint.config, checkpoint.variables, shifted.images, shifted.depths)
        reference = None
    text = format_table(table, reference=reference)
    print(text)
    io.atomic_write_text(out_dir / "metrics.md", f"No-adaptation metrics of {weights} on {dataset}\n\n```\n{text}\n```\n")
    io.atomic_write_json(out_dir / "metrics.json", {"weights": str(weights), "dataset": dataset, "metrics": table})
    return table


def main(argv: Sequence[str] | None = None) -> Dict[str, Any]:
    args = parse_args(argv)
    enable_compilation_cache()
    if args.refresh_table:
        return refresh_table(args.preset, progress=args.progress)
    if args.weights is not None:
        return evaluate_checkpoint(args.weights, args.out, preset=args.preset, dataset=args.dataset,
                                   data_root=args.data_root, data_split=args.data_split, progress=args.progress)
    t0 = time.time()
    meta = run(args.config, args.out, preset=args.preset, progress=args.progress, ship=args.ship)
    print(f"total wall time {time.time() - t0:.0f} s")
    return meta


if __name__ == "__main__":
    main(sys.argv[1:])
