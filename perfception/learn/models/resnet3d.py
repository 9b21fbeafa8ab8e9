"""Sparse 3D ResNets for classification (the paper's Table a.2 backbones).

Stem: a 3^3 submanifold convolution to 64 channels. Then four stages, each
a kernel-2 stride-2 convolution followed by residual blocks at 64, 128, 256
and 512 planes; global pooling per sample; dropout; a linear head.
"""

from __future__ import annotations

import torch
from torch import nn

from ..sparse import GlobalPool, SparseTensor
from .blocks import BasicBlock, Bottleneck, conv_bn_relu, make_layer

CONFIGS = {
    "ResNet14": (BasicBlock, (1, 1, 1, 1)),
    "ResNet18": (BasicBlock, (2, 2, 2, 2)),
    "ResNet34": (BasicBlock, (3, 4, 6, 3)),
    "ResNet50": (Bottleneck, (3, 4, 6, 3)),
    "ResNet101": (Bottleneck, (3, 4, 23, 3)),
}
PLANES = (64, 128, 256, 512)
INIT_DIM = 64


class SampleDropout(nn.Dropout):
    """Dropout of (B, C) rows whose masks may be drawn per sample: with
    ``seeds`` set (one int per row, for the next forward only), row ``i``'s
    mask comes from its own generator, so a sample is dropped alike in
    whichever process or batch it is (:mod:`..distributed`); without, it is
    ``nn.Dropout``."""

    seeds: list | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        seeds, self.seeds = self.seeds, None
        if not self.training or self.p == 0 or seeds is None:
            return super().forward(x)
        if len(seeds) != len(x):
            raise ValueError(f"{len(seeds)} dropout seeds for {len(x)} rows")
        keep = torch.stack(
            [
                torch.rand(x.shape[1], generator=torch.Generator().manual_seed(int(s)), dtype=torch.float64)
                for s in seeds
            ]
        )
        return x * (keep >= self.p).to(device=x.device, dtype=x.dtype) / (1 - self.p)


class ResNet3d(nn.Module):
    """A sparse 3D ResNet classifier: SparseTensor in, (B, num_classes) logits out."""

    def __init__(self, name: str, in_channels: int, num_classes: int, pool: str = "avg+max", dropout: float = 0.3):
        super().__init__()
        if name not in CONFIGS:
            raise ValueError(f"unknown model {name!r}; choose one of {', '.join(CONFIGS)}")
        block, layers = CONFIGS[name]
        self.name = name
        self.stem = conv_bn_relu(in_channels, INIT_DIM, 3)
        stages, c = [], INIT_DIM
        for planes, n in zip(PLANES, layers):
            layer, c_out = make_layer(block, c, planes, n)
            stages.append(nn.Sequential(conv_bn_relu(c, c, 2, 2), layer))
            c = c_out
        self.stages = nn.Sequential(*stages)
        self.pool = GlobalPool(pool)
        self.dropout = SampleDropout(dropout)
        self.head = nn.Linear(c * (2 if pool == "avg+max" else 1), num_classes)

    def forward(self, x: SparseTensor) -> torch.Tensor:
        return self.head(self.dropout(self.pool(self.stages(self.stem(x)))))


def resnet3d(name: str, in_channels: int, num_classes: int, **kw) -> ResNet3d:
    return ResNet3d(name, in_channels, num_classes, **kw)
