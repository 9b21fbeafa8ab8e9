"""Batch norm, a residual and a ReLU over a feature matrix: ``relu(bn(x) + r)``.

Every residual block of a Res16UNet ends in batch norm, then the skip's sum,
then a ReLU; the others in batch norm and a ReLU. Over (n, C) voxel features
PyTorch runs these as three ops of a read and a write each, forward and
backward. Two implementations of the same function, chosen by ``backend``
as in :mod:`.conv`:

* ``"torch"``: ``F.batch_norm``, ``+``, ``relu``; any device (CUDA included).
* ``"kernel"``: the C++/OpenMP kernel (``csrc/sparse_conv_cpu.cpp``): in
  training mode, one pass for the batch's statistics and one that writes
  ``y``; backward, one for the two channel sums and one that writes ``dx``
  (the ReLU's mask read from ``y``). CPU, float32/float64. In eval mode the
  op is an affine map, and PyTorch's path is used.
* ``"auto"`` (default): ``"kernel"`` where it applies, ``"torch"`` otherwise.

The two agree to rounding: the kernel sums in double, and forms the variance
as E[x^2] - E[x]^2 in double (no cancellation for float32 features).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from . import conv


class NormActFunction(torch.autograd.Function):
    """``y = act(bn(x) + r)`` on the kernel, with the batch's statistics;
    returns ``y`` and the batch's mean and biased variance (not differentiable)."""

    @staticmethod
    def forward(ctx, x, weight, bias, residual, relu: bool, eps: float, mod):
        x = x.contiguous()
        y = torch.empty_like(x)
        mean, var, invstd = (x.new_empty(x.shape[1]) for _ in range(3))
        r = residual.contiguous() if residual is not None else x.new_empty(0)
        mod.norm_act_forward(y, mean, var, invstd, x, weight.contiguous(), bias.contiguous(), r, relu, eps)
        ctx.save_for_backward(x, y, weight, mean, invstd)
        ctx.relu, ctx.mod, ctx.has_residual = relu, mod, residual is not None
        ctx.mark_non_differentiable(mean, var)
        return y, mean, var

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y, _grad_mean, _grad_var):
        x, y, weight, mean, invstd = ctx.saved_tensors
        gx, gw, gb = torch.empty_like(x), torch.empty_like(weight), torch.empty_like(weight)
        gr = torch.empty_like(x) if ctx.has_residual and ctx.needs_input_grad[3] else x.new_empty(0)
        ctx.mod.norm_act_backward(
            gx, gw, gb, gr, grad_y.contiguous(), x, y, weight.contiguous(), mean, invstd, ctx.relu
        )
        return gx, gw, gb, (gr if gr.numel() else None), None, None, None


def batch_norm_act(
    x: torch.Tensor,
    weight: torch.Tensor | None,
    bias: torch.Tensor | None,
    running_mean: torch.Tensor | None,
    running_var: torch.Tensor | None,
    training: bool,
    factor: float,
    eps: float,
    residual: torch.Tensor | None = None,
    relu: bool = True,
    backend: str = "auto",
) -> torch.Tensor:
    """``relu(batch_norm(x) + residual)`` over (n, C) features.

    Args mean what ``F.batch_norm``'s do (``factor``: its ``momentum``, the
    running statistics' update weight; the running variance is updated with
    the unbiased batch variance, as PyTorch does). ``residual``: (n, C) or
    None; ``relu``: whether the ReLU follows. Returns (n, C).
    """
    mod = None
    if training and weight is not None and bias is not None and x.dim() == 2 and x.shape[0] > 1:
        if weight.dtype == x.dtype and (residual is None or residual.dtype == x.dtype):
            mod = conv._kernel_for(x, backend)
    if mod is None:
        y = F.batch_norm(x, running_mean, running_var, weight, bias, training, factor, eps)
        if residual is not None:
            y = y + residual
        return torch.relu_(y) if relu else y
    y, mean, var = NormActFunction.apply(x, weight, bias, residual, relu, eps, mod)
    with torch.no_grad():
        if running_mean is not None:
            running_mean.lerp_(mean, factor)
        if running_var is not None:
            n = x.shape[0]
            running_var.lerp_(var * (n / (n - 1)), factor)
    return y
