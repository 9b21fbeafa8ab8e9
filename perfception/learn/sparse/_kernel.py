"""The fused C++/OpenMP sparse-convolution kernel (``csrc/sparse_conv_cpu.cpp``),
built on first use (see :mod:`perfception.extension`), and every call into it.

One side of the sparse ops' backend seam; :mod:`._torch_impl` is the other,
with the same functions, signatures and outputs (``tests/learn/
test_sparse_backends.py`` runs both). :class:`.backend.Backend` picks one.

* the convolution: from a cached (n_out, K) neighbour table
  (:meth:`~.kernel_map.KernelMap.table`), each thread computes whole blocks
  of output rows over all offsets, with no gathered blocks and no scatter
  pass; CPU, float32/float64.
* batch norm + residual + ReLU in training mode: one pass for the batch's
  statistics and one that writes ``y``; backward, one for the two channel
  sums and one that writes ``dx`` (the ReLU's mask read from ``y``).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch.autograd.function import once_differentiable

from ...extension import CppKernel

CSRC = Path(__file__).with_name("csrc")
#: the build of the kernel (its rule picks the backend: :class:`perfception.extension.Backend`)
KERNEL = CppKernel(
    "perfception_sparse_conv_cpu",
    CSRC / "sparse_conv_cpu.cpp",
    "fused CPU sparse-convolution kernel",
    headers=tuple(sorted((CSRC / "sparse").glob("*.h"))),
)


def load_kernel(verbose: bool = False):
    """The compiled sparse-convolution module, or None if it cannot be built."""
    return KERNEL.load(verbose)


def _mod():
    """The compiled module, or the error saying why it cannot be built (the "kernel" backend's rule)."""
    return KERNEL.for_backend("kernel")


def conv_forward(feats: torch.Tensor, weight: torch.Tensor, kmap) -> torch.Tensor:
    """(n_in, C_in) features, (K, C_in, C_out) weight -> (n_out, C_out)."""
    mod = _mod()
    out = feats.new_empty(kmap.n_out, weight.shape[2])
    mod.conv(out, feats.contiguous(), weight.contiguous(), kmap.table(mod))
    return out


def conv_backward(feats, weight, kmap, grad_out, need_input: bool, need_weight: bool) -> tuple:
    """Gradients of :func:`conv_forward` w.r.t. features and weight (None where not needed)."""
    mod = _mod()
    grad_out = grad_out.contiguous()
    grad_in = grad_w = None
    if need_input:
        # The transposed map's table: for each input row, the output rows it fed.
        grad_in = grad_out.new_empty(kmap.n_in, weight.shape[1])
        mod.conv(grad_in, grad_out, weight.transpose(1, 2).contiguous(), kmap.transposed().table(mod))
    if need_weight:
        grad_w = torch.zeros_like(weight)
        mod.weight_grad(grad_w, feats.contiguous(), grad_out, kmap.table(mod))
    return grad_in, grad_w


class _NormAct(torch.autograd.Function):
    """``y = act(bn(x) + r)`` with the batch's statistics; returns ``y`` and
    the batch's mean and biased variance (not differentiable)."""

    @staticmethod
    def forward(ctx, x, weight, bias, residual, relu: bool, eps: float):
        mod = _mod()
        x = x.contiguous()
        y = torch.empty_like(x)
        mean, var, invstd = (x.new_empty(x.shape[1]) for _ in range(3))
        r = residual.contiguous() if residual is not None else x.new_empty(0)
        mod.norm_act_forward(y, mean, var, invstd, x, weight.contiguous(), bias.contiguous(), r, relu, eps)
        ctx.save_for_backward(x, y, weight, mean, invstd)
        ctx.relu, ctx.has_residual = relu, residual is not None
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y, _grad_mean, _grad_var):
        x, y, weight, mean, invstd = ctx.saved_tensors
        gx, gw, gb = torch.empty_like(x), torch.empty_like(weight), torch.empty_like(weight)
        gr = torch.empty_like(x) if ctx.has_residual and ctx.needs_input_grad[3] else x.new_empty(0)
        args = (gx, gw, gb, gr, grad_y.contiguous(), x, y, weight.contiguous(), mean, invstd, ctx.relu)
        _mod().norm_act_backward(*args)
        return gx, gw, gb, (gr if gr.numel() else None), None, None


def batch_norm_act(x, weight, bias, residual, relu: bool, eps: float) -> tuple:
    """Training-mode ``act(bn(x) + residual)`` of (n, C) features with the
    batch's statistics: ``(y, mean, biased variance)`` (differentiable in
    ``x``, ``weight``, ``bias`` and ``residual``)."""
    return _NormAct.apply(x, weight, bias, residual, relu, eps)
