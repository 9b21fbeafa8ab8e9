"""Sparse convolution as gather - GEMM - scatter, with a hand-written backward.

For each kernel offset k the pairs (in_k, out_k) of the kernel map select
rows: ``out[out_k] += feats[in_k] @ W[k]``. Within one offset every input and
every output row appears at most once, so the scatter never collides; the
submanifold centre offset is the identity and is a plain matmul.

The backward re-walks the same pairs: ``grad_in[in_k] += grad_out[out_k] @
W[k]^T`` and ``grad_W[k] = feats[in_k]^T @ grad_out[out_k]``. Autograd
through the gathers would store every gathered block; this stores only the
inputs and the weight.

The sums run on a backend (:mod:`.backend`: the fused kernel, or
PyTorch's ``index_select`` - ``mm`` - ``index_add_`` per offset).
"""

from __future__ import annotations

import torch

from ....shapes import check_shape
from ..backend import Backend
from ..kernel_map import KernelMap


def conv_forward(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, backend: str = "auto") -> torch.Tensor:
    """(n_in, C_in) features, (K, C_in, C_out) weight -> (n_out, C_out)."""
    return Backend.of(backend, feats).ops.conv_forward(feats, weight, kmap)


def conv_backward(
    feats: torch.Tensor,
    weight: torch.Tensor,
    kmap: KernelMap,
    grad_out: torch.Tensor,
    need_input: bool,
    need_weight: bool,
    backend: str = "auto",
):
    """Gradients of :func:`conv_forward` w.r.t. features and weight (None where not needed)."""
    ops = Backend.of(backend, grad_out).ops
    return ops.conv_backward(feats, weight, kmap, grad_out, need_input, need_weight)


class SparseConvFunction(torch.autograd.Function):
    """Autograd wrapper of :func:`conv_forward` / :func:`conv_backward`."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, backend: str = "auto") -> torch.Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap, ctx.backend = kmap, backend
        return conv_forward(feats, weight, kmap, backend)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        gi, gw = conv_backward(
            feats, weight, ctx.kmap, grad_out, ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.backend
        )
        return gi, gw, None, None


def sparse_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, backend: str = "auto") -> torch.Tensor:
    """Differentiable sparse convolution of ``feats`` through ``kmap`` (see the
    module docstring for ``backend``).

    Args:
        feats: (n_in, C_in) features of the map's input rows.
        weight: (K, C_in, C_out), K = the map's kernel volume (27 for 3^3).
        kmap: the (input row, output row) pairs per offset.
    Returns:
        (n_out, C_out) features of the map's output rows.

    On a 3^3 kernel with all weight on the centre offset, a submanifold
    convolution is a plain matrix product:

    >>> import torch
    >>> from perfception.learn.sparse.coords import CoordinateSet
    >>> from perfception.learn.sparse.kernel_map import submanifold_map
    >>> cs = CoordinateSet.build(torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1], [0, 2, 2, 2]], dtype=torch.int32))
    >>> kmap = submanifold_map(cs, kernel_size=3)
    >>> w = torch.zeros(27, 2, 1); w[13] = torch.tensor([[1.0], [2.0]])
    >>> sparse_conv(torch.tensor([[1.0, 1], [2, 0], [0, 3]]), w, kmap, backend="torch").tolist()
    [[3.0], [2.0], [6.0]]
    """
    sizes = check_shape("sparse_conv", "feats", feats, (kmap.n_in, "C_in"))
    check_shape("sparse_conv", "weight", weight, (kmap.volume, "C_in", None), sizes)
    return SparseConvFunction.apply(feats, weight, kmap, backend)
