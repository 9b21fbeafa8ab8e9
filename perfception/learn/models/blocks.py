"""Residual blocks on sparse tensors (MinkowskiEngine's BasicBlock and Bottleneck)."""

from __future__ import annotations

from torch import nn

from ..sparse import SparseBatchNorm, SparseConv3d, SparseTensor


def conv_bn_relu(
    c_in: int, c_out: int, kernel_size: int = 3, stride: int = 1, transposed: bool = False, bn_momentum: float = 0.1
) -> nn.Sequential:
    return nn.Sequential(
        SparseConv3d(c_in, c_out, kernel_size, stride, transposed=transposed),
        SparseBatchNorm(c_out, momentum=bn_momentum, relu=True),
    )


def shortcut(c_in: int, c_out: int, bn_momentum: float) -> nn.Module | None:
    """A residual branch's projection: None (identity) where the channels
    match, else a 1^3 convolution and batch norm."""
    if c_in == c_out:
        return None
    return nn.Sequential(SparseConv3d(c_in, c_out, 1), SparseBatchNorm(c_out, momentum=bn_momentum))


class ResidualBlock(nn.Module):
    """Convolutions of ``kernels`` (each with batch norm and ReLU; the last's
    ReLU after the residual's sum) and a residual connection (a 1^3
    convolution + batch norm where channels change). The layers are
    ``conv1, norm1, conv2, ...``, MinkowskiEngine's names."""

    kernels: tuple[int, ...] = ()
    expansion = 1

    def __init__(self, c_in: int, planes: int, bn_momentum: float = 0.1):
        super().__init__()
        c_out = planes * self.expansion
        widths = [c_in, *[planes] * (len(self.kernels) - 1), c_out]
        for i, k in enumerate(self.kernels, 1):
            self.add_module(f"conv{i}", SparseConv3d(widths[i - 1], widths[i], k))
            self.add_module(f"norm{i}", SparseBatchNorm(widths[i], momentum=bn_momentum, relu=True))
        self.downsample = shortcut(c_in, c_out, bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        last = len(self.kernels)
        out = x
        for i in range(1, last):
            out = self.get_submodule(f"norm{i}")(self.get_submodule(f"conv{i}")(out))
        res = x if self.downsample is None else self.downsample(x)
        conv, norm = self.get_submodule(f"conv{last}"), self.get_submodule(f"norm{last}")
        return norm(conv(out), residual=res)  # relu(bn(conv) + res)


class BasicBlock(ResidualBlock):
    """Two 3^3 submanifold convolutions."""

    kernels = (3, 3)


class Bottleneck(ResidualBlock):
    """1^3 reduce, 3^3, 1^3 expand (x4)."""

    kernels = (1, 3, 1)
    expansion = 4


def make_layer(block, c_in: int, planes: int, blocks: int, bn_momentum: float = 0.1) -> tuple[nn.Sequential, int]:
    """``blocks`` residual blocks; returns the layer and its output channels."""
    layers = []
    for _ in range(blocks):
        layers.append(block(c_in, planes, bn_momentum))
        c_in = planes * block.expansion
    return nn.Sequential(*layers), c_in
