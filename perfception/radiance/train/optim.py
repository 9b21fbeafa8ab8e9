"""RMSProp on the rows a step touched, as the reference (svox2) updates
them; its learning rates follow :class:`..config.LRSchedule`."""

from __future__ import annotations

import torch


class RMSProp:
    """RMSProp on one parameter tensor, updating only the rows given by
    ``mask`` (the voxels a step touched), as svox2 does."""

    def __init__(self, param: torch.Tensor, beta: float = 0.95, eps: float = 1e-8):
        self.beta, self.eps = beta, eps
        self.avg_sq = torch.zeros_like(param)

    def step(self, param: torch.Tensor, grad: torch.Tensor, lr: float, mask: torch.Tensor | None = None) -> None:
        if mask is None:
            self.avg_sq.mul_(self.beta).addcmul_(grad, grad, value=1 - self.beta)
            param.addcdiv_(grad, self.avg_sq.sqrt().add_(self.eps), value=-lr)
            return
        idx = torch.nonzero(mask).squeeze(1)
        g = grad.index_select(0, idx)
        a = self.avg_sq.index_select(0, idx).mul_(self.beta).addcmul_(g, g, value=1 - self.beta)
        self.avg_sq.index_copy_(0, idx, a)
        p = param.index_select(0, idx).addcdiv_(g, a.sqrt().add_(self.eps), value=-lr)
        param.index_copy_(0, idx, p)

    def state_dict(self) -> dict:
        return {"avg_sq": self.avg_sq, "beta": self.beta, "eps": self.eps}

    def load_state_dict(self, d: dict) -> None:
        self.avg_sq = d["avg_sq"].clone()
        self.beta, self.eps = d["beta"], d["eps"]


def rmsprop_step_rows(
    rows: torch.Tensor,
    density: torch.Tensor,
    grad_density: torch.Tensor,
    opt_density: RMSProp,
    sh: torch.Tensor,
    grad_sh: torch.Tensor,
    opt_sh: RMSProp,
    *,
    lr_density: float,
    lr_sh: float,
    backend: str = "auto",
) -> None:
    """One RMSProp step of both groups on ``rows`` (int64, each once): the
    voxels the step touched, as svox2 updates. The kernel fuses both groups
    in one pass (and refuses non-contiguous values, which it cannot update in
    place); ``torch`` runs :meth:`RMSProp.step` on each group."""
    from ..render.backend import Backend

    ops = Backend.of(backend, density.device).ops
    ops.rmsprop_step_rows(
        rows, density, grad_density, opt_density, sh, grad_sh, opt_sh, lr_density=lr_density, lr_sh=lr_sh
    )
