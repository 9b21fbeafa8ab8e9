"""Global pooling of a sparse tensor: one feature vector per batch element."""

from __future__ import annotations

import torch

from ..tensor import SparseTensor


def global_avg_pool(x: SparseTensor) -> torch.Tensor:
    """(B, C): mean of each batch element's voxel features."""
    b = x.batch_index
    n = x.batch_size
    s = x.feats.new_zeros(n, x.feats.shape[1]).index_add_(0, b, x.feats)
    cnt = torch.bincount(b, minlength=n).clamp_(min=1).to(x.feats.dtype)
    return s / cnt[:, None]


def global_max_pool(x: SparseTensor) -> torch.Tensor:
    """(B, C): channel-wise max over each batch element's voxels."""
    b = x.batch_index
    n = x.batch_size
    out = x.feats.new_full((n, x.feats.shape[1]), float("-inf"))
    return out.scatter_reduce(0, b[:, None].expand_as(x.feats), x.feats, reduce="amax", include_self=True)
