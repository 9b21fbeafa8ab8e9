"""Layers on sparse tensors: thin ``nn.Module`` wrappers over :mod:`.functional`
(torchsparse's ``nn.modules`` beside its ``nn.functional``)."""

from __future__ import annotations

import math

import torch
from torch import nn

from .functional import batch_norm_act, global_avg_pool, global_max_pool, same_coordinates, sparse_conv
from .tensor import SparseTensor


class SparseConv3d(nn.Module):
    """A 3D convolution on a sparse tensor.

    * ``kernel_size=3, stride=1``: submanifold (the output sites are the input's);
    * ``kernel_size=1``: a per-voxel linear map;
    * ``stride=2`` (kernel 2 or 3): onto the input's downsampled sites (tensor stride x 2);
    * ``transposed=True, stride=2, kernel_size=2``: back onto exactly the finer
      sites the input was downsampled from.

    The weight is (K, C_in, C_out) with offsets ordered as in
    :mod:`.kernel_map`; initialised like MinkowskiEngine (Kaiming normal on
    fan-out). ``backend``: where it runs (:mod:`.backend`).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        bias: bool = False,
        transposed: bool = False,
        backend: str = "auto",
    ):
        super().__init__()
        if stride not in (1, 2):
            raise ValueError("stride must be 1 or 2")
        if transposed and (stride != 2 or kernel_size != 2):
            raise ValueError("transposed convolutions are kernel 2, stride 2")
        if stride == 1 and kernel_size not in (1, 3):
            raise ValueError("stride-1 convolutions are kernel 1 or 3 (submanifold)")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.transposed = kernel_size, stride, transposed
        #: where the convolution runs (:mod:`.backend`; :func:`.backend.use_backend` sets a whole model's)
        self.backend = backend
        volume = kernel_size**3
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        nn.init.normal_(self.weight, std=math.sqrt(2.0 / (out_channels * volume)))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def extra_repr(self) -> str:
        kind = (
            "transposed"
            if self.transposed
            else ("submanifold" if self.stride == 1 and self.kernel_size == 3 else f"stride {self.stride}")
        )
        shape = f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"
        return f"{shape}, {kind}, bias={self.bias is not None}"

    def forward(self, x: SparseTensor) -> SparseTensor:
        m = x.manager
        if self.kernel_size == 1:
            out_feats, out_coords = x.feats @ self.weight[0], x.coords
        elif self.transposed:
            if x.coords.parent is None:
                raise ValueError(
                    "a transposed convolution needs a tensor that was downsampled by a stride-2 convolution"
                )
            out_coords = x.coords.parent
            out_feats = sparse_conv(
                x.feats, self.weight, m.transposed_map(x.coords, out_coords, self.kernel_size), self.backend
            )
        elif self.stride == 2:
            out_coords, _ = m.downsample(x.coords)
            out_feats = sparse_conv(
                x.feats, self.weight, m.strided_map(x.coords, out_coords, self.kernel_size), self.backend
            )
        else:
            out_coords = x.coords
            out_feats = sparse_conv(x.feats, self.weight, m.submanifold_map(x.coords, self.kernel_size), self.backend)
        if self.bias is not None:
            out_feats = out_feats + self.bias
        return SparseTensor(out_feats, out_coords, m)


def update_weight(bn: nn.modules.batchnorm._BatchNorm) -> float:
    """The running statistics' update weight of this forward, counting the
    batch as ``nn.BatchNorm*.forward`` does (``momentum``, or 1/batches
    seen when it is None)."""
    factor = 0.0 if bn.momentum is None else bn.momentum
    if bn.training and bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        if bn.momentum is None:
            factor = 1.0 / float(bn.num_batches_tracked)
    return factor


class SparseBatchNorm(nn.BatchNorm1d):
    """Batch norm over all voxels of the batch, per channel; with
    ``relu=True`` a ReLU follows, after the ``residual`` given to
    :meth:`forward` is added: ``relu(bn(x) + residual)`` in one op (see
    :mod:`.norm`; ``backend`` as there). The parameters and running
    statistics are ``nn.BatchNorm1d``'s, so state dicts are unchanged."""

    def __init__(
        self,
        num_features: int,
        eps: float = 1e-5,
        momentum: float | None = 0.1,
        relu: bool = False,
        backend: str = "auto",
        **kw,
    ):
        super().__init__(num_features, eps, momentum, **kw)
        self.relu, self.backend = relu, backend
        #: the ranks whose voxels the training statistics span (:func:`..distributed.convert_sync_batch_norm`)
        self.ranks = None

    def extra_repr(self) -> str:
        return super().extra_repr() + (", relu=True" if self.relu else "")

    def forward(self, x: SparseTensor, residual: SparseTensor | None = None) -> SparseTensor:  # type: ignore[override]
        if residual is not None:
            same_coordinates("a batch norm's residual", x, residual)
        factor = update_weight(self)
        batch_stats = self.training or self.running_mean is None
        keep = not self.training or self.track_running_stats
        if self.training and self.ranks is not None and self.ranks.active:
            return x.replace(self._synced(x.feats, factor, keep, residual))
        feats = batch_norm_act(
            x.feats,
            self.weight,
            self.bias,
            self.running_mean if keep else None,
            self.running_var if keep else None,
            batch_stats,
            factor,
            self.eps,
            None if residual is None else residual.feats,
            self.relu,
            self.backend,
        )
        return x.replace(feats)

    def _synced(self, feats, factor: float, keep: bool, residual: SparseTensor | None):
        """Training with the statistics of every rank's voxels (:mod:`..distributed`)."""
        from ..distributed import synced_batch_norm

        y = synced_batch_norm(
            feats,
            self.weight,
            self.bias,
            self.running_mean if keep else None,
            self.running_var if keep else None,
            factor,
            self.eps,
            self.ranks,
        )
        if residual is not None:
            y = y + residual.feats
        return torch.relu(y) if self.relu else y


class SparseReLU(nn.Module):
    def __init__(self, inplace: bool = True):
        super().__init__()
        self.inplace = inplace

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu_(x.feats) if self.inplace else torch.relu(x.feats))


class SparseDropout(nn.Dropout):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseLinear(nn.Linear):
    """A per-voxel linear layer (a 1x1x1 convolution with bias)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class GlobalPool(nn.Module):
    """Global pooling per batch element: ``"avg"``, ``"max"`` or ``"avg+max"`` (concatenated)."""

    def __init__(self, mode: str = "avg"):
        super().__init__()
        if mode not in ("avg", "max", "avg+max"):
            raise ValueError(f"unknown pooling {mode!r}")
        self.mode = mode

    def forward(self, x: SparseTensor) -> torch.Tensor:
        if self.mode == "avg":
            return global_avg_pool(x)
        if self.mode == "max":
            return global_max_pool(x)
        return torch.cat([global_avg_pool(x), global_max_pool(x)], 1)
