"""Skip connections on sparse tensors: features of tensors on the same voxels
concatenated (U-Net skips) or summed (residuals)."""

from __future__ import annotations

import torch

from ..tensor import SparseTensor


def same_coordinates(what: str, first: SparseTensor, *others: SparseTensor) -> None:
    """Raise ValueError unless every tensor is on ``first``'s coordinate set
    (the same object: features row for row on the same voxels)."""
    if any(t.coords is not first.coords for t in others):
        raise ValueError(f"{what} needs tensors on the same coordinate set (row i of each on the same voxel)")


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate features of tensors on the same voxels (skip connections)."""
    same_coordinates("cat", *tensors)
    return tensors[0].replace(torch.cat([t.feats for t in tensors], 1))


def add(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Sum features of tensors on the same voxels (residual connections)."""
    same_coordinates("add", a, b)
    return a.replace(a.feats + b.feats)
