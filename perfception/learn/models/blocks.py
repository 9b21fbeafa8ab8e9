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


class BasicBlock(nn.Module):
    """Two 3^3 submanifold convolutions with batch norm, and a residual
    connection (a 1^3 convolution + batch norm where channels change)."""

    expansion = 1

    def __init__(self, c_in: int, planes: int, bn_momentum: float = 0.1):
        super().__init__()
        c_out = planes * self.expansion
        self.conv1 = SparseConv3d(c_in, planes, 3)
        self.norm1 = SparseBatchNorm(planes, momentum=bn_momentum, relu=True)
        self.conv2 = SparseConv3d(planes, c_out, 3)
        self.norm2 = SparseBatchNorm(c_out, momentum=bn_momentum, relu=True)
        self.downsample = shortcut(c_in, c_out, bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.norm1(self.conv1(x))
        res = x if self.downsample is None else self.downsample(x)
        return self.norm2(self.conv2(out), residual=res)  # relu(bn(conv2) + res)


class Bottleneck(nn.Module):
    """1^3 reduce, 3^3, 1^3 expand (x4), with a residual connection."""

    expansion = 4

    def __init__(self, c_in: int, planes: int, bn_momentum: float = 0.1):
        super().__init__()
        c_out = planes * self.expansion
        self.conv1 = SparseConv3d(c_in, planes, 1)
        self.norm1 = SparseBatchNorm(planes, momentum=bn_momentum, relu=True)
        self.conv2 = SparseConv3d(planes, planes, 3)
        self.norm2 = SparseBatchNorm(planes, momentum=bn_momentum, relu=True)
        self.conv3 = SparseConv3d(planes, c_out, 1)
        self.norm3 = SparseBatchNorm(c_out, momentum=bn_momentum, relu=True)
        self.downsample = shortcut(c_in, c_out, bn_momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.norm2(self.conv2(self.norm1(self.conv1(x))))
        res = x if self.downsample is None else self.downsample(x)
        return self.norm3(self.conv3(out), residual=res)  # relu(bn(conv3) + res)


def make_layer(block, c_in: int, planes: int, blocks: int, bn_momentum: float = 0.1) -> tuple[nn.Sequential, int]:
    """``blocks`` residual blocks; returns the layer and its output channels."""
    layers = []
    for _ in range(blocks):
        layers.append(block(c_in, planes, bn_momentum))
        c_in = planes * block.expansion
    return nn.Sequential(*layers), c_in
