"""The PyTorch side of the sparse ops' backend seam (any device, CUDA
included): :mod:`._kernel`'s functions with the same signatures and outputs.

The convolution is ``index_select`` - ``mm`` - ``index_add_`` per offset;
within one offset every input and every output row appears at most once,
so the scatter never collides, and the submanifold centre offset (the
identity) is a plain matmul.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _start(x: torch.Tensor, w_centre: torch.Tensor | None, n_rows: int, width: int) -> torch.Tensor:
    """The running sum: the identity offset's product ``x @ w_centre`` (a plain
    matmul), or zeros (n_rows, width) when the map has none."""
    if w_centre is not None:
        return x @ w_centre
    return x.new_zeros(n_rows, width)


def conv_forward(feats: torch.Tensor, weight: torch.Tensor, kmap) -> torch.Tensor:
    """(n_in, C_in) features, (K, C_in, C_out) weight -> (n_out, C_out)."""
    out = _start(feats, weight[kmap.identity] if kmap.identity >= 0 else None, kmap.n_out, weight.shape[2])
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


def conv_backward(feats, weight, kmap, grad_out, need_input: bool, need_weight: bool) -> tuple:
    """Gradients of :func:`conv_forward` w.r.t. features and weight (None where not needed)."""
    grad_out = grad_out.contiguous()
    centre = kmap.identity
    grad_in = None
    if need_input:
        grad_in = _start(grad_out, weight[centre].t() if centre >= 0 else None, kmap.n_in, weight.shape[1])
    grad_w = torch.zeros_like(weight) if need_weight else None
    if need_weight and centre >= 0:
        grad_w[centre] = feats.t() @ grad_out
    for k in range(kmap.volume):
        if k == centre:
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


def batch_norm_act(x, weight, bias, residual, relu: bool, eps: float) -> tuple:
    """Training-mode ``act(bn(x) + residual)`` with the batch's statistics:
    ``(y, mean, biased variance)``, by ``F.batch_norm``, ``+`` and ``relu``."""
    y = F.batch_norm(x, None, None, weight, bias, True, 0.0, eps)
    if residual is not None:
        y = y + residual
    with torch.no_grad():
        var, mean = torch.var_mean(x, 0, correction=0)
    return (torch.relu_(y) if relu else y), mean, var
