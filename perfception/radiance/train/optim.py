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
    voxels the step touched, as svox2 updates. ``backend`` ``auto`` fuses
    both groups in one pass of the C++ kernel on CPU; ``torch`` (or no
    kernel, or CUDA) runs :meth:`RMSProp.step` on each group."""
    from .._kernel import kernel_for

    mod = kernel_for(backend, density.device)
    if mod is not None and density.is_contiguous() and sh.is_contiguous():
        mod.rmsprop_rows(
            rows.contiguous(),
            density,
            grad_density.contiguous(),
            opt_density.avg_sq,
            sh,
            grad_sh.contiguous(),
            opt_sh.avg_sq,
            lr_density,
            lr_sh,
            opt_density.beta,
            opt_density.eps,
            torch.get_num_threads(),
        )
        return
    mask = torch.zeros(len(density), dtype=torch.bool, device=density.device)
    mask[rows] = True
    opt_density.step(density, grad_density, lr_density, mask)
    opt_sh.step(sh, grad_sh, lr_sh, mask)
