"""Batch norm, a residual and a ReLU over a feature matrix: ``relu(bn(x) + r)``.

Every residual block of a Res16UNet ends in batch norm, then the skip's sum,
then a ReLU; the others in batch norm and a ReLU. Over (n, C) voxel features
PyTorch runs these as three ops of a read and a write each, forward and
backward; the kernel (:mod:`._kernel`) reads the matrix twice each way. In
eval mode the op is an affine map, and PyTorch's path is used on either
backend. The two agree to rounding: the kernel sums in double, and forms
the variance as E[x^2] - E[x]^2 in double (no cancellation for float32
features).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..backend import Backend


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
    fused = training and weight is not None and bias is not None and x.dim() == 2 and x.shape[0] > 1
    if not (fused and weight.dtype == x.dtype and (residual is None or residual.dtype == x.dtype)):
        y = F.batch_norm(x, running_mean, running_var, weight, bias, training, factor, eps)
        if residual is not None:
            y = y + residual
        return torch.relu_(y) if relu else y
    y, mean, var = Backend.of(backend, x).ops.batch_norm_act(x, weight, bias, residual, relu, eps)
    with torch.no_grad():
        if running_mean is not None:
            running_mean.lerp_(mean, factor)
        if running_var is not None:
            n = x.shape[0]
            running_var.lerp_(var * (n / (n - 1)), factor)
    return y
