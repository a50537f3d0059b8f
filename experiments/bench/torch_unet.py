"""The Pano3D-layout UNet of ``pcal_jax.model`` in PyTorch: what the torch section times, and
the reference the weight-import tests load into the Flax UNet.

Built from Pano3D's construction rules: ``enc`` / ``down`` / ``bottleneck`` / ``up`` / ``dec`` /
``pred`` ModuleDicts and Sequentials, ReLU then BatchNorm, the anti-aliased max-pool with a
registered blur buffer, bilinear ×2 then a 1×1 projection. Its state-dict keys are Pano3D's
(``enc.enc_block{f}.enc{f}_{i}.conv.weight``, ``…activation.bn.*``, ``down.down{f}.filter``,
``bottleneck.bottleneck{i}``, ``up.up{f}.1.weight``, ``dec.dec_block{f}.dec{f}_{i}``,
``pred.conv``), so ``pcal_jax.convert.import_pano3d_state_dict(net.state_dict())`` gives the Flax
variables of exactly this network.

Import this module only where torch is wanted: torch is an optional extra. The modules keep
no config object, only layers, so a pickled network needs nothing but torch to load.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


class ReluBN(nn.Module):
    def __init__(self, channels: int, eps: float, momentum: float):
        super().__init__()
        self.bn = nn.BatchNorm2d(channels, eps=eps, momentum=momentum)

    def forward(self, x):
        return self.bn(torch.relu(x))


class ConvBlock(nn.Module):
    def __init__(self, cin: int, cout: int, eps: float, momentum: float):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1)
        self.activation = ReluBN(cout, eps, momentum)

    def forward(self, x):
        return self.activation(self.conv(x))


class AntialiasedMaxPool(nn.Module):
    """Max-pool 3×3 stride 1 pad 1, reflect-pad 1, depthwise [1,2,1]×[1,2,1]/16 blur with stride 2."""

    def __init__(self, channels: int):
        super().__init__()
        self.pool = nn.MaxPool2d(3, stride=1, padding=1)
        self.pad = nn.ReflectionPad2d(1)
        a = torch.tensor([1.0, 2.0, 1.0])
        blur = a[:, None] * a[None, :]
        self.register_buffer("filter", (blur / blur.sum())[None, None].repeat(channels, 1, 1, 1))

    def forward(self, x):
        return nn.functional.conv2d(self.pad(self.pool(x)), self.filter, stride=2, groups=x.shape[1])


class Prediction(nn.Module):
    def __init__(self, cin: int, bias: float):
        super().__init__()
        self.conv = nn.Conv2d(cin, 1, 1)
        nn.init.constant_(self.conv.bias, bias)

    def forward(self, x):
        return torch.relu(self.conv(x))


def _blocks(prefix: str, cin: int, cout: int, count: int, eps: float, momentum: float) -> nn.Sequential:
    block = nn.Sequential()
    for i in range(count):
        block.add_module(f"{prefix}{i}", ConvBlock(cin if i == 0 else cout, cout, eps, momentum))
    return block


class UNet(nn.Module):
    """``forward(x (B, 3, H, W)) -> depth (B, H, W)``; ``momentum`` in PyTorch's convention."""

    def __init__(self, features: Sequence[int] = (4, 8), bottleneck: int = 16, convs_per_block: int = 2,
                 bottleneck_blocks: int = 2, *, eps: float = 1e-5, momentum: float = 0.1, depth_bias: float = 1.0):
        super().__init__()
        self.enc, self.down = nn.ModuleDict(), nn.ModuleDict()
        cin = 3
        for f in features:
            self.enc[f"enc_block{f}"] = _blocks(f"enc{f}_", cin, f, convs_per_block, eps, momentum)
            self.down[f"down{f}"] = AntialiasedMaxPool(f)
            cin = f
        self.bottleneck = _blocks("bottleneck", cin, bottleneck, bottleneck_blocks, eps, momentum)
        self.up, self.dec = nn.ModuleDict(), nn.ModuleDict()
        for f in reversed(features):
            self.up[f"up{f}"] = nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                                              nn.Conv2d(2 * f, f, 1, bias=False))
            self.dec[f"dec_block{f}"] = _blocks(f"dec{f}_", 2 * f, f, convs_per_block, eps, momentum)
        self.pred = Prediction(features[0], depth_bias)

    def forward(self, x):
        skips = []
        for enc, down in zip(self.enc.values(), self.down.values()):
            skips.append(enc(x))
            x = down(skips[-1])
        x = self.bottleneck(x)
        for up, dec, skip in zip(self.up.values(), self.dec.values(), reversed(skips)):
            x = dec(torch.cat([up(x), skip], dim=1))
        return self.pred(x)[:, 0]


def torch_unet(config) -> UNet:
    """The UNet of a ``pcal_jax.model.ModelConfig`` (random init, train mode)."""
    return UNet(config.features, config.bottleneck, config.convs_per_block, config.bottleneck_blocks,
                eps=config.bn_epsilon, momentum=1.0 - config.bn_momentum, depth_bias=config.depth_bias_init)


@torch.no_grad()
def randomize_batch_norm(net: nn.Module) -> nn.Module:
    """Random running statistics and affine parameters in every BatchNorm (from torch's global
    generator), so that no normalisation is an identity in a comparison."""
    for module in net.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.running_mean.uniform_(-0.3, 0.3)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.uniform_(0.5, 1.5)
            module.bias.uniform_(-0.2, 0.2)
            module.num_batches_tracked.fill_(7)
    return net
