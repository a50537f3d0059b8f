"""The depth network: a Flax UNet with the layout of the Pano3D UNet (Albanis et al. 2021).

The paper calibrates the Pano3D UNet trained on Matterport3D; this module builds the same
network with a configurable width so that it can be trained here (DESIGN.md §8 costs):

* encoder, for each ``f`` in ``features``: two blocks ``conv3×3 (bias) → ReLU → BatchNorm``
  (Pano3D's ``relu_bn2d`` activation applies the ReLU *before* the BatchNorm), then an
  anti-aliased max-pool (max 3×3 stride 1 pad 1, reflect-pad 1, depthwise blur
  ``[1,2,1]⊗[1,2,1]/16`` stride 2);
* bottleneck: two such blocks with ``bottleneck`` channels;
* decoder, for each ``f`` in ``reversed(features)``: bilinear ×2 upsampling (PyTorch's
  ``align_corners=False``), conv1×1 without bias to ``f`` channels, concatenation
  ``[upsampled, skip]``, two blocks;
* prediction: conv1×1 (bias) → ReLU: metric *range* depth in metres, ≥ 0.

Variable names mirror the PyTorch state-dict keys one to one, so that an importer only maps
the leaf names (``weight → kernel`` (transposed), ``bn.weight → scale``, ``running_mean →
mean``, ``running_var → var``)::

    enc.enc_block32.enc32_0.conv.weight           params/enc/enc_block32/enc32_0/conv/kernel
    enc.enc_block32.enc32_0.activation.bn.bias    params/enc/enc_block32/enc32_0/activation/bn/bias
    ...activation.bn.running_mean                 batch_stats/enc/.../activation/bn/mean
    bottleneck.bottleneck0.conv.weight            params/bottleneck/bottleneck0/conv/kernel
    up.up512.1.weight                             params/up/up512/1/kernel
    dec.dec_block512.dec512_0.conv.weight         params/dec/dec_block512/dec512_0/conv/kernel
    pred.conv.weight                              params/pred/conv/kernel
    down.down32.filter                            (a constant, not a variable: the fixed blur)

Differences from PyTorch that an importer must know: Flax kernels are HWIO (PyTorch OIHW);
Flax's BatchNorm momentum is ``1 − torch_momentum`` (0.9 here = PyTorch's 0.1) and it keeps
the *biased* batch variance in its running average (PyTorch keeps the unbiased one).

Convolutions zero-pad in both directions as Pano3D does (no circular padding), so the network
is not exactly yaw-equivariant; training augments with yaw rolls instead.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping, Tuple

import jax
import jax.numpy as jnp
import flax.linen as nn

from pcal_jax import sphere, validate

Array = jax.Array

__all__ = [
    "ModelConfig",
    "MODEL_PRESETS",
    "UNet",
    "make_model",
    "init_variables",
    "count_params",
    "max_pool_3x3",
    "antialiased_max_pool",
    "upsample_bilinear_2x",
]


def _int_tuple(label: str, values: Any) -> Tuple[int, ...]:
    """A sequence of positive integers as a tuple of ints; InvalidValue naming ``label`` otherwise."""
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise validate.InvalidValue(f"{label} must be a tuple of positive integers, got {values!r}")
    return tuple(validate.number(f"{label}[{i}]", v, integer=True, positive=True) for i, v in enumerate(values))


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Width and normalisation of the Pano3D-layout UNet.

    Attributes:
      features: channels of each encoder level (and, reversed, of the decoder); the number
        of levels is ``len(features)``, so inputs must have H and W divisible by
        ``2 ** len(features)``.
      bottleneck: channels of the two bottleneck blocks; Pano3D uses ``2 * features[-1]``
        (its first up-projection maps ``2f → f``), which is required here too.
      convs_per_block: conv blocks per encoder/decoder level (Pano3D: 2).
      bottleneck_blocks: conv blocks in the bottleneck (Pano3D: 2).
      bn_momentum: Flax BatchNorm momentum (running = m · running + (1 − m) · batch);
        0.9 is PyTorch's default momentum 0.1.
      bn_epsilon: BatchNorm epsilon (PyTorch default 1e-5).
      depth_bias_init: initial bias of the prediction conv, in metres. A positive start
        keeps the final ReLU alive at initialisation (a network that starts at 0 everywhere
        would get no gradient through the ReLU); it does not change the architecture.
      resolution: (H, W) the preset is meant for; informative (the network runs at any
        size divisible by ``2 ** len(features)``).
    """

    features: Tuple[int, ...] = (32, 64, 128, 256, 512)
    bottleneck: int = 1024
    convs_per_block: int = 2
    bottleneck_blocks: int = 2
    bn_momentum: float = 0.9
    bn_epsilon: float = 1e-5
    depth_bias_init: float = 1.0
    resolution: Tuple[int, int] = (256, 512)

    def __post_init__(self):
        """Types and ranges of every field (``validate``): InvalidValue naming the field and value.

        ``features`` and ``resolution`` may be any sequence of integers (a JSON list too);
        they are stored as tuples of ints, and NumPy integers as ints.
        """
        features = _int_tuple("ModelConfig.features", self.features)
        resolution = _int_tuple("ModelConfig.resolution", self.resolution)
        if not features:
            raise validate.InvalidValue(f"ModelConfig.features must be a non-empty tuple of positive ints, "
                                        f"got {self.features!r}")
        if len(resolution) != 2:
            raise validate.InvalidValue(f"ModelConfig.resolution must be (height, width), got {self.resolution!r}")
        object.__setattr__(self, "features", features)
        object.__setattr__(self, "resolution", resolution)
        for name in ("bottleneck", "convs_per_block", "bottleneck_blocks"):  # stored as int (JSON-able)
            object.__setattr__(self, name, validate.number(f"ModelConfig.{name}", getattr(self, name), integer=True,
                                                           positive=True))
        if self.bottleneck != 2 * features[-1]:
            raise validate.InvalidValue(
                f"ModelConfig.bottleneck must be 2 * features[-1] = {2 * features[-1]} (Pano3D's first "
                f"up-projection maps 2f -> f), got {self.bottleneck}"
            )
        validate.number("ModelConfig.bn_momentum", self.bn_momentum, low=0, high=1, high_open=True)
        validate.number("ModelConfig.bn_epsilon", self.bn_epsilon, positive=True)
        validate.number("ModelConfig.depth_bias_init", self.depth_bias_init)
        multiple = self.size_multiple
        if resolution[0] % multiple or resolution[1] % multiple:
            raise validate.InvalidValue(f"ModelConfig.resolution {resolution} is not divisible by 2**levels = {multiple}")

    @property
    def size_multiple(self) -> int:
        """H and W of an input must be multiples of this (one halving per level)."""
        return 2 ** len(self.features)

    def bottleneck_shape(self, height: int, width: int) -> Tuple[int, int]:
        """Spatial size of the bottleneck feature map for an H × W input."""
        return height // self.size_multiple, width // self.size_multiple

    def to_dict(self) -> dict:
        """JSON-friendly dict (tuples become lists); inverse of ``from_dict``."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ModelConfig":
        """Rebuild a config from ``to_dict`` output; unknown keys are an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown ModelConfig fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


# smoke: 2 levels, for tests at 16×32 (bottleneck 4×8). default: the first four levels of
# Pano3D at a quarter of its width, for 64×128, so the bottleneck is 4×8 (DESIGN.md §8: XLA's
# CPU conv is pathologically slow at 2×4, the bottleneck a 5-level net would have); ≈ 0.45 M
# parameters. Half width (16…128, ≈ 1.8 M) was measured too: same source_val quality after
# 400 steps (δ1 0.93 vs 0.94) at ≈ 2× the cost per image, which every adaptation step of the
# sweep would pay. paper: Pano3D itself (≈ 29 M).
MODEL_PRESETS = {
    "smoke": ModelConfig(features=(4, 8), bottleneck=16, resolution=(16, 32)),
    "default": ModelConfig(features=(8, 16, 32, 64), bottleneck=128, resolution=(64, 128)),
    "paper": ModelConfig(features=(32, 64, 128, 256, 512), bottleneck=1024, resolution=(256, 512)),
}


@jax.custom_vjp
def max_pool_3x3(x: Array) -> Array:
    """3×3 max, stride 1, padding 1 (padded cells never win): (B, H, W, C) -> (B, H, W, C).

    The same values and the same gradient as ``flax.linen.max_pool(x, (3, 3), (1, 1),
    ((1, 1), (1, 1)))`` — the gradient goes to the *first* maximum of each window in
    row-major order, as XLA's select-and-scatter and PyTorch's max-pool do — written as
    maxima of shifted slices instead of XLA's reduce-window/select-and-scatter pair. Exact, and
    no slower in the whole network (``python -m experiments.bench --sections maxpool`` measures
    it; docs/decisions.md).
    """
    return _pool_3x3(x)[1]


def _pool_3x3(x: Array) -> Tuple[Array, Array]:
    """(−inf-padded input (B, H+2, W+2, C), 3×3 maxima (B, H, W, C))."""
    height, width = x.shape[1:3]
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    rows = jnp.maximum(jnp.maximum(padded[:, :, 0:width], padded[:, :, 1:width + 1]), padded[:, :, 2:width + 2])
    pooled = jnp.maximum(jnp.maximum(rows[:, 0:height], rows[:, 1:height + 1]), rows[:, 2:height + 2])
    return padded, pooled


def _max_pool_3x3_fwd(x: Array):
    # Only the input is kept for the backward pass (the maxima are recomputed there, a few
    # elementwise passes): at the paper preset the pools' inputs are among the largest
    # activations, and keeping padded copies and outputs too would raise the step's peak memory.
    return _pool_3x3(x)[1], x


def _max_pool_3x3_bwd(x, grad):
    padded, pooled = _pool_3x3(x)
    height, width = pooled.shape[1:3]
    taps = [(dy, dx) for dy in range(3) for dx in range(3)]  # row-major window order
    # Which tap of each window holds its first maximum (that one takes the window's gradient).
    first = jnp.full(pooled.shape, len(taps), jnp.int32)
    for k in reversed(range(len(taps))):
        dy, dx = taps[k]
        first = jnp.where(padded[:, dy:dy + height, dx:dx + width] == pooled, k, first)
    # Kept as one array: fused into the sum below, XLA would recompute it for every tap.
    first = jax.lax.optimization_barrier(first)
    # Input (a, b) is tap (dy, dx) of the window at (a + 1 − dy, b + 1 − dx): read both arrays
    # shifted (padded by one window, which takes no gradient) and sum the nine shares in tap
    # order. One elementwise pass; in-place slice updates would each copy the whole array.
    pad = ((0, 0), (1, 1), (1, 1), (0, 0))
    first, grad = jnp.pad(first, pad, constant_values=-1), jnp.pad(grad, pad)
    total = None
    for k, (dy, dx) in enumerate(taps):
        window = (slice(None), slice(2 - dy, 2 - dy + height), slice(2 - dx, 2 - dx + width))
        share = jnp.where(first[window] == k, grad[window], 0.0)
        total = share if total is None else total + share
    return (total,)


max_pool_3x3.defvjp(_max_pool_3x3_fwd, _max_pool_3x3_bwd)


def antialiased_max_pool(x: Array) -> Array:
    """Pano3D's ``AntialiasedMaxPool2d`` (kernel 3): (B, H, W, C) -> (B, ⌈H/2⌉, ⌈W/2⌉, C).

    Max-pool 3×3, stride 1, padding 1 (padded cells never win: −inf), reflect-pad by 1, then
    the depthwise blur ``[1,2,1]⊗[1,2,1]/16`` with stride 2. The blur is separable, so it is
    applied as two strided 1-D passes of slices: cheaper on CPU than a grouped conv and exact
    up to float rounding.
    """
    return _blur_down_2x(_blur_down_2x(max_pool_3x3(x), 1), 2)


def _blur_down_taps(x: Array, axis: int) -> Array:
    # Reflect-pad by one, then taps 2i, 2i+1, 2i+2 of the padded axis weighted [1, 2, 1] / 4.
    n = x.shape[axis]
    out = (n - 1) // 2 + 1
    pad = [(0, 0)] * x.ndim
    pad[axis] = (1, 1)
    padded = jnp.pad(x, pad, mode="reflect")

    def taps(start):
        return jax.lax.slice_in_dim(padded, start, start + 2 * out - 1, stride=2, axis=axis)

    return (taps(0) + 2.0 * taps(1) + taps(2)) * 0.25


def _blur_down_2x(x: Array, axis: int) -> Array:
    """One axis of the anti-aliasing blur: (…, n, …) -> (…, ⌈n/2⌉, …); exact gradient for even n.

    Autodiff of the strided slices gives interior-padded pads, which XLA:CPU runs at well under
    1 GB/s (the pool's backward at 64×128×8 took 9.0 ms, the max-pool's share 1.3); for even n
    (every UNet level: sizes are multiples of 2**levels) the transpose is written out instead.
    """
    if x.shape[axis] % 2:
        return _blur_down_taps(x, axis)
    return _blur_down_even(x, axis)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _blur_down_even(x: Array, axis: int) -> Array:
    return _blur_down_taps(x, axis)


def _blur_down_even_fwd(x: Array, axis: int):
    return _blur_down_taps(x, axis), None


def _blur_down_even_bwd(axis: int, _, grad: Array):
    # Output k reads padded 2k, 2k+1, 2k+2 = input 2k−1, 2k, 2k+1 (input −1 is input 1, the
    # reflection). So input 2k gets g[k] / 2, input 2k+1 gets (g[k] + g[k+1]) / 4, and input 1
    # also g[0] / 4.
    m = grad.shape[axis]
    head = jax.lax.slice_in_dim(grad, 0, 1, axis=axis)
    rest = jax.lax.slice_in_dim(grad, 1, m, axis=axis)
    following = jnp.concatenate([rest, jnp.zeros_like(head)], axis=axis)
    reflected = jnp.concatenate([head, jnp.zeros_like(rest)], axis=axis)
    return (_interleave(0.5 * grad, 0.25 * (grad + following + reflected), axis),)


_blur_down_even.defvjp(_blur_down_even_fwd, _blur_down_even_bwd)


def _interleave(even: Array, odd: Array, axis: int) -> Array:
    """(…, n, …) twice -> (…, 2n, …): ``even`` at 2i, ``odd`` at 2i + 1."""
    stacked = jnp.stack([even, odd], axis=axis + 1)
    return stacked.reshape(even.shape[:axis] + (2 * even.shape[axis],) + even.shape[axis + 1:])


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _upsample_axis_2x(x: Array, axis: int) -> Array:
    # PyTorch bilinear, align_corners=False, scale 2: output 2i samples source i − 1/4 and
    # 2i + 1 samples i + 1/4; source coordinates are clamped at the borders (edge replicate).
    # The neighbours as shifted slices, not gathers: a gather's gradient is a scatter-add,
    # which XLA:CPU runs element by element.
    n = x.shape[axis]
    prev = jnp.concatenate([jax.lax.slice_in_dim(x, 0, 1, axis=axis), jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)],
                           axis=axis)
    nxt = jnp.concatenate([jax.lax.slice_in_dim(x, 1, n, axis=axis), jax.lax.slice_in_dim(x, n - 1, n, axis=axis)],
                          axis=axis)
    return _interleave(0.75 * x + 0.25 * prev, 0.75 * x + 0.25 * nxt, axis)


def _upsample_axis_2x_fwd(x: Array, axis: int):
    return _upsample_axis_2x(x, axis), None


def _upsample_axis_2x_bwd(axis: int, _, grad: Array):
    # The transpose, one pass (autodiff's slices, pads and concatenates ran 2 × slower): input i
    # takes 3/4 of outputs 2i and 2i + 1, 1/4 of output 2i + 2 (its right neighbour's even
    # output) and 1/4 of output 2i − 1; at the borders the clamped taps fall back on themselves.
    n = grad.shape[axis] // 2
    pairs = grad.reshape(grad.shape[:axis] + (n, 2) + grad.shape[axis + 1:])
    even = jax.lax.index_in_dim(pairs, 0, axis + 1, keepdims=False)
    odd = jax.lax.index_in_dim(pairs, 1, axis + 1, keepdims=False)
    right = jnp.concatenate([jax.lax.slice_in_dim(even, 1, n, axis=axis), jax.lax.slice_in_dim(odd, n - 1, n, axis=axis)],
                            axis=axis)
    left = jnp.concatenate([jax.lax.slice_in_dim(even, 0, 1, axis=axis), jax.lax.slice_in_dim(odd, 0, n - 1, axis=axis)],
                           axis=axis)
    return (0.75 * (even + odd) + 0.25 * (right + left),)


_upsample_axis_2x.defvjp(_upsample_axis_2x_fwd, _upsample_axis_2x_bwd)


def upsample_bilinear_2x(x: Array) -> Array:
    """Bilinear ×2 upsampling as PyTorch's ``interpolate(scale_factor=2, mode="bilinear")``.

    (B, H, W, C) -> (B, 2H, 2W, C); separable, edge-replicating (``align_corners=False``).
    """
    return _upsample_axis_2x(_upsample_axis_2x(x, 1), 2)


class ReluBN(nn.Module):
    """Pano3D's ``ReLu_BN``: BatchNorm(ReLU(x)); the BatchNorm is named ``bn``."""

    momentum: float
    epsilon: float

    @nn.compact
    def __call__(self, x: Array, train: bool) -> Array:
        bn = nn.BatchNorm(use_running_average=not train, momentum=self.momentum, epsilon=self.epsilon, name="bn")
        return bn(nn.relu(x))


class ConvBlock(nn.Module):
    """Pano3D's ``Conv2dBlock`` with ``relu_bn2d``: conv3×3 (bias, zero pad 1) → ReLU → BN."""

    features: int
    momentum: float
    epsilon: float

    @nn.compact
    def __call__(self, x: Array, train: bool) -> Array:
        x = nn.Conv(self.features, (3, 3), padding=((1, 1), (1, 1)), name="conv")(x)
        return ReluBN(self.momentum, self.epsilon, name="activation")(x, train)


class Blocks(nn.Module):
    """A PyTorch ``nn.Sequential`` of conv blocks named ``{prefix}{i}``."""

    features: Tuple[int, ...]
    prefix: str
    momentum: float
    epsilon: float

    @nn.compact
    def __call__(self, x: Array, train: bool) -> Array:
        for i, f in enumerate(self.features):
            x = ConvBlock(f, self.momentum, self.epsilon, name=f"{self.prefix}{i}")(x, train)
        return x


class Stages(nn.Module):
    """A PyTorch ``nn.ModuleDict`` of per-level block stacks, called one level at a time.

    ``Stages(kind="enc")(x, f, ...)`` runs the child ``enc_block{f}`` whose blocks are named
    ``enc{f}_{i}`` (likewise ``dec``); children are created on first use, one per level.
    """

    kind: str
    momentum: float
    epsilon: float

    @nn.compact
    def __call__(self, x: Array, level: int, num_blocks: int, train: bool) -> Array:
        blocks = Blocks((level,) * num_blocks, f"{self.kind}{level}_", self.momentum, self.epsilon,
                        name=f"{self.kind}_block{level}")
        return blocks(x, train)


class UpProject(nn.Module):
    """Pano3D's ``up{f}``: Sequential(Upsample ×2, conv1×1 no bias) — the conv is child ``1``."""

    features: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return nn.Conv(self.features, (1, 1), use_bias=False, name="1")(upsample_bilinear_2x(x))


class Up(nn.Module):
    """Pano3D's ``up`` ModuleDict: child ``up{f}`` per level."""

    @nn.compact
    def __call__(self, x: Array, level: int) -> Array:
        return UpProject(level, name=f"up{level}")(x)


class Prediction(nn.Module):
    """Pano3D's ``pred``: conv1×1 with bias (child ``conv``) → ReLU: metric range depth ≥ 0."""

    bias_init: float

    @nn.compact
    def __call__(self, x: Array) -> Array:
        conv = nn.Conv(1, (1, 1), name="conv", bias_init=nn.initializers.constant(self.bias_init))
        return nn.relu(conv(x))[..., 0]


class UNet(nn.Module):
    """Pano3D-layout UNet (see the module docstring for the layout and variable names).

    Call as ``model.apply({"params": p, "batch_stats": s}, images, train=False)``; with
    ``train=True`` BatchNorm normalises with the batch statistics and updates the running
    ones, so pass ``mutable=["batch_stats"]`` and receive ``(outputs, {"batch_stats": ...})``.
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, images: Array, *, train: bool, return_features: bool = False):
        """Predict range depth.

        Args:
          images: float (B, H, W, 3) RGB in [0, 1]; H and W multiples of
            ``config.size_multiple``. Shape and dtype are checked always, values (finite,
            in [0, 1]) on eager calls only (``_check_images``).
          train: BatchNorm mode (batch statistics and running-average updates when True).
          return_features: also return the last decoder features.

        Returns:
          depth (B, H, W) float32 ≥ 0, or ``(depth, features)`` with features
          (B, H, W, config.features[0]) when ``return_features``.
        """
        cfg = self.config
        images = _check_images(images, cfg)
        bn = dict(momentum=cfg.bn_momentum, epsilon=cfg.bn_epsilon)
        enc = Stages("enc", name="enc", **bn)
        dec = Stages("dec", name="dec", **bn)
        up = Up(name="up")

        skips = []
        x = images
        for f in cfg.features:
            x = enc(x, f, cfg.convs_per_block, train)
            skips.append(x)
            x = antialiased_max_pool(x)  # Pano3D's down.down{f}: no trainable variables
        x = Blocks((cfg.bottleneck,) * cfg.bottleneck_blocks, "bottleneck", name="bottleneck", **bn)(x, train)
        for f, skip in zip(reversed(cfg.features), reversed(skips)):
            x = jnp.concatenate([up(x, f), skip], axis=-1)
            x = dec(x, f, cfg.convs_per_block, train)
        depth = Prediction(cfg.depth_bias_init, name="pred")(x)
        if return_features:
            return depth, x
        return depth


def _check_images(images: Array, cfg: ModelConfig) -> Array:
    """The UNet's input contract; returns ``images`` as a jax array.

    Always (shapes and dtypes are static, so under ``jax.jit`` too, at trace time): a batch
    (B, H, W, 3) — one panorama (H, W, 3) is refused with a hint to add the batch axis, as
    BatchNorm in train mode needs the batch —, floating point, H and W multiples of
    ``config.size_multiple``. Eagerly only (concrete arrays; a traced argument under jit,
    vmap or grad is not checked): every value finite and in [0, 1] (within
    ``sphere.IMAGE_RANGE_TOLERANCE``).
    """
    images = jnp.asarray(images)
    if images.ndim == 3 and images.shape[-1] == 3:
        raise ValueError(f"UNet: images must be a batch (B, H, W, 3), got one panorama of shape {images.shape}; "
                         "pass images[None] for a batch of one")
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"UNet: images must be a batch (B, H, W, 3), got shape {images.shape}")
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise TypeError(f"UNet: images must be float in [0, 1], got dtype {images.dtype}")
    _, height, width, _ = images.shape
    multiple = cfg.size_multiple
    if height % multiple or width % multiple:
        raise ValueError(
            f"UNet: image size {height}x{width} is not divisible by 2**levels = {multiple} "
            f"(features {cfg.features}); resize or use fewer levels"
        )
    sphere._check_image_values("UNet", "images", images)
    return images


def make_model(config: ModelConfig | str) -> UNet:
    """The UNet of a ``ModelConfig`` or of a preset name in ``MODEL_PRESETS``."""
    if isinstance(config, str):
        if config not in MODEL_PRESETS:
            raise KeyError(f"unknown model preset {config!r}; choose from {sorted(MODEL_PRESETS)}")
        config = MODEL_PRESETS[config]
    if not isinstance(config, ModelConfig):
        raise TypeError(f"make_model takes a ModelConfig or a preset name, got {type(config).__name__}")
    return UNet(config)


def init_variables(model: UNet, key: Array, *, height: int | None = None, width: int | None = None) -> dict:
    """Fresh ``{"params": ..., "batch_stats": ...}`` for ``model`` (shapes do not depend on H, W).

    ``height``/``width`` default to the smallest valid size (``config.size_multiple``): the
    variables are the same at every size, and a small trace keeps this cheap even for the
    paper preset. The compiled initialiser is cached per (config, size).

    Checks: ``model`` a ``UNet``; ``height``/``width`` positive integers, multiples of
    ``config.size_multiple`` (InvalidValue naming the argument and value).
    """
    if not isinstance(model, UNet):
        raise TypeError(f"init_variables: model must be a UNet (make_model), got {type(model).__name__}")
    cfg = model.config
    size = {}
    for name, value in (("height", height), ("width", width)):
        value = cfg.size_multiple if value is None else validate.number(f"init_variables: {name}", value,
                                                                         integer=True, positive=True)
        if value % cfg.size_multiple:
            raise validate.InvalidValue(f"init_variables: {name} must be a multiple of 2**levels = "
                                        f"{cfg.size_multiple} (features {cfg.features}), got {value}")
        size[name] = value
    return _compiled_init(cfg, size["height"], size["width"])(key)


@functools.lru_cache(maxsize=16)
def _compiled_init(cfg: ModelConfig, height: int, width: int):
    model = UNet(cfg)
    dummy = jnp.zeros((1, height, width, 3), jnp.float32)

    def init(key):
        # Flax draws every initialiser from its own fold_in/split of the key; with threefry
        # keys XLA's CPU compile of those few dozen unrolled hashes takes 10-20 s on this
        # machine (measured), with an RngBitGenerator key about 1 s. So the given key seeds
        # an "rbg" key: deterministic for a given key, backend and XLA version (init values
        # may differ across XLA versions; trained weights are saved, not re-derived).
        rbg_key = jax.random.wrap_key_data(jax.random.bits(key, (4,), jnp.uint32), impl="rbg")
        variables = model.init(rbg_key, dummy, train=False)
        return {"params": variables["params"], "batch_stats": variables["batch_stats"]}

    return jax.jit(init)


def count_params(tree: Any) -> int:
    """Total number of scalars in a pytree of arrays."""
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))
