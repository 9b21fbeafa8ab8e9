"""Sparse convolution as gather - GEMM - scatter, with a hand-written backward.

For each kernel offset k the pairs (in_k, out_k) of the kernel map select
rows: ``out[out_k] += feats[in_k] @ W[k]``. Within one offset every input and
every output row appears at most once, so the scatter never collides; the
submanifold centre offset is the identity and is a plain matmul.

The backward re-walks the same pairs: ``grad_in[in_k] += grad_out[out_k] @
W[k]^T`` and ``grad_W[k] = feats[in_k]^T @ grad_out[out_k]``, gathering
``grad_out[out_k]`` once for both. Autograd through the gathers would store
every gathered block; this stores only the inputs and the weight.
"""

from __future__ import annotations

import torch

from .kernel_map import KernelMap


def conv_forward(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """(n_in, C_in) features, (K, C_in, C_out) weight -> (n_out, C_out)."""
    c_out = weight.shape[2]
    if kmap.identity >= 0:
        out = feats @ weight[kmap.identity]
    else:
        out = feats.new_zeros(kmap.n_out, c_out)
    for k in range(kmap.volume):
        if k == kmap.identity:
            continue
        i, o = kmap.in_idx[k], kmap.out_idx[k]
        if len(i) == 0:
            continue
        block = feats.index_select(0, i) @ weight[k]
        if kmap.outputs_disjoint:
            out.index_copy_(0, o, block)
        else:
            out.index_add_(0, o, block)
    return out


def conv_backward(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, grad_out: torch.Tensor, need_input: bool, need_weight: bool):
    """Gradients of :func:`conv_forward` w.r.t. features and weight (None where not needed)."""
    grad_out = grad_out.contiguous()
    grad_in = None
    if need_input:
        if kmap.identity >= 0:
            grad_in = grad_out @ weight[kmap.identity].t()
        else:
            grad_in = feats.new_zeros(kmap.n_in, weight.shape[1])
    grad_w = torch.zeros_like(weight) if need_weight else None
    if need_weight and kmap.identity >= 0:
        grad_w[kmap.identity] = feats.t() @ grad_out
    for k in range(kmap.volume):
        if k == kmap.identity:
            continue
        i, o = kmap.in_idx[k], kmap.out_idx[k]
        if len(i) == 0:
            continue
        g = grad_out.index_select(0, o)
        if need_input:
            block = g @ weight[k].t()
            if kmap.inputs_disjoint:
                grad_in.index_copy_(0, i, block)
            else:
                grad_in.index_add_(0, i, block)
        if need_weight:
            torch.mm(feats.index_select(0, i).t(), g, out=grad_w[k])
    return grad_in, grad_w


class SparseConvFunction(torch.autograd.Function):
    """Autograd wrapper of :func:`conv_forward` / :func:`conv_backward`."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        return conv_forward(feats, weight, kmap)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        gi, gw = conv_backward(feats, weight, ctx.kmap, grad_out, ctx.needs_input_grad[0], ctx.needs_input_grad[1])
        return gi, gw, None


def sparse_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """Differentiable sparse convolution of ``feats`` through ``kmap``."""
    if weight.shape[0] != kmap.volume:
        raise ValueError(f"weight has {weight.shape[0]} kernel offsets, the map {kmap.volume}")
    if feats.shape[0] != kmap.n_in:
        raise ValueError(f"{feats.shape[0]} input rows, the map expects {kmap.n_in}")
    return SparseConvFunction.apply(feats, weight, kmap)
