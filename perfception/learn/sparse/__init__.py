"""Coordinate-hash sparse convolution in PyTorch (MinkowskiEngine's design):
coordinates hashed once, kernel maps built once per (coordinates, kernel,
stride) and cached in a shared manager, features moved by gather - GEMM -
scatter with a hand-written backward. Runs on CPU and CUDA (a fused C++
kernel beside the PyTorch path on the CPU). The ops are functions in
:mod:`.functional`, the layers :mod:`.modules` over them."""

from .coords import CoordinateSet, pack, unique_coordinates, unpack
from .functional import (
    SparseConvFunction,
    add,
    cat,
    conv_backward,
    conv_forward,
    global_avg_pool,
    global_max_pool,
    sparse_conv,
)
from .kernel_map import KernelMap, kernel_offsets
from .manager import CoordinateManager
from .modules import GlobalPool, SparseBatchNorm, SparseConv3d, SparseDropout, SparseLinear, SparseReLU
from .tensor import SparseTensor, batch_coordinates
from .voxelize import Voxelization, devoxelize, majority_label, voxelize

__all__ = [
    "SparseConvFunction",
    "conv_backward",
    "conv_forward",
    "sparse_conv",
    "CoordinateSet",
    "pack",
    "unique_coordinates",
    "unpack",
    "KernelMap",
    "kernel_offsets",
    "CoordinateManager",
    "GlobalPool",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseDropout",
    "SparseLinear",
    "SparseReLU",
    "add",
    "cat",
    "global_avg_pool",
    "global_max_pool",
    "SparseTensor",
    "batch_coordinates",
    "Voxelization",
    "devoxelize",
    "majority_label",
    "voxelize",
]
