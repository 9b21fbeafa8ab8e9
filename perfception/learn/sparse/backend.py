"""The sparse ops' backend seam: ``"kernel"`` (the fused C++/OpenMP CPU kernel,
:mod:`._kernel`, every compiled call), ``"torch"`` (:mod:`._torch_impl`, any
device) or ``"auto"`` (the kernel for CPU float32/float64 tensors when it
builds, else PyTorch). The two agree to floating-point rounding (only the
order of sums differs).

A run resolves its backend once and sets it on its model
(:func:`use_backend`); each op also takes a name and resolves it for its
tensors.
"""

from __future__ import annotations

import torch
from torch import nn

from ... import extension
from ._kernel import KERNEL


class Backend(extension.Backend):
    """The sparse ops' resolved backend: its ops are :mod:`._kernel`'s or :mod:`._torch_impl`'s."""

    IMPLEMENTATIONS = {"kernel": "perfception.learn.sparse._kernel", "torch": "perfception.learn.sparse._torch_impl"}

    @classmethod
    def of(cls, backend: str, t: torch.Tensor) -> Backend:
        """``backend`` resolved for tensor ``t`` (its device and dtype; a resolved one as it is)."""
        usable = t.dtype in (torch.float32, torch.float64)
        return cls.resolve(KERNEL, backend, t.device, usable, needs=f"CPU float32/float64 tensors ({t.dtype} given)")


def use_backend(model: nn.Module, backend: str) -> nn.Module:
    """Set ``backend`` on every sparse op of ``model`` (its convolutions and
    batch norms); returns ``model``."""
    for m in model.modules():
        if hasattr(m, "backend"):
            m.backend = backend
    return model
