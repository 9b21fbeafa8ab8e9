"""The sparse ops as functions of features, weights and kernel maps
(torchsparse's ``nn.functional``): the convolution with its hand-written
backward, the fused batch norm, global pooling and skip connections. Each
compiled call goes through the backend seam (:mod:`..backend`); the layers
that hold weights are in :mod:`..modules`."""

from .conv import SparseConvFunction, conv_backward, conv_forward, sparse_conv
from .norm import batch_norm_act
from .pool import global_avg_pool, global_max_pool
from .skip import add, cat, same_coordinates

__all__ = [
    "SparseConvFunction",
    "add",
    "batch_norm_act",
    "cat",
    "conv_backward",
    "conv_forward",
    "global_avg_pool",
    "global_max_pool",
    "same_coordinates",
    "sparse_conv",
]
