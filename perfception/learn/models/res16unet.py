"""Res16UNet segmentation networks, exactly as the paper's Table a.3
(MinkowskiEngine's Res16UNet14A, 18A and 34C).

Encoder: a 3^3 convolution (32), then four times a kernel-2 stride-2
convolution and residual blocks (tensor strides 2, 4, 8, 16). Decoder:
four kernel-2 stride-2 transposed convolutions, each followed by
concatenation with the encoder features of that stride and residual
blocks. A final 1^3 convolution (with bias) gives per-voxel class logits.
Every convolution but the last has batch norm and ReLU after it.
"""

from __future__ import annotations

from torch import nn

from ..sparse import SparseConv3d, SparseTensor, cat
from .blocks import BasicBlock, conv_bn_relu, make_layer

INIT_DIM = 32
CONFIGS = {
    "Res16UNet14A": ((1, 1, 1, 1, 1, 1, 1, 1), (32, 64, 128, 256, 128, 128, 96, 96)),
    "Res16UNet18A": ((2, 2, 2, 2, 2, 2, 2, 2), (32, 64, 128, 256, 128, 128, 96, 96)),
    "Res16UNet34C": ((2, 3, 4, 6, 2, 2, 2, 2), (32, 64, 128, 256, 256, 128, 96, 96)),
}


class Res16UNet(nn.Module):
    """SparseTensor (N, in_channels) in, SparseTensor (N, num_classes) logits out, same voxels."""

    def __init__(self, name: str, in_channels: int, num_classes: int, bn_momentum: float = 0.02):
        super().__init__()
        if name not in CONFIGS:
            raise ValueError(f"unknown model {name!r}; choose one of {', '.join(CONFIGS)}")
        layers, planes = CONFIGS[name]
        self.name = name
        m = bn_momentum
        self.conv0 = conv_bn_relu(in_channels, INIT_DIM, 3, bn_momentum=m)
        c = INIT_DIM
        self.down, self.enc = nn.ModuleList(), nn.ModuleList()
        skips = [INIT_DIM]
        for i in range(4):
            self.down.append(conv_bn_relu(c, c, 2, 2, bn_momentum=m))
            layer, c = make_layer(BasicBlock, c, planes[i], layers[i], m)
            self.enc.append(layer)
            skips.append(c)
        self.up, self.dec = nn.ModuleList(), nn.ModuleList()
        for i in range(4, 8):
            self.up.append(conv_bn_relu(c, planes[i], 2, 2, transposed=True, bn_momentum=m))
            skip = skips[7 - i]  # the encoder output at the stride this stage returns to
            layer, c = make_layer(BasicBlock, planes[i] + skip, planes[i], layers[i], m)
            self.dec.append(layer)
        self.final = SparseConv3d(c, num_classes, 1, bias=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.conv0(x)
        feats = [out]
        for down, enc in zip(self.down, self.enc):
            out = enc(down(out))
            feats.append(out)
        for i, (up, dec) in enumerate(zip(self.up, self.dec)):
            out = dec(cat(up(out), feats[3 - i]))
        return self.final(out)


def res16unet(name: str, in_channels: int, num_classes: int, **kw) -> Res16UNet:
    return Res16UNet(name, in_channels, num_classes, **kw)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
