"""The PyTorch side of the backend seam (CPU or CUDA): every op of
:mod:`._kernel` with the same signature and the same outputs, by tensor ops
and autograd. The PyTorch path keeps no state between calls: its gradients
are fresh each step, so ``dirty`` has nothing to do.
"""

from __future__ import annotations

import torch


def render(grid, rays, background: torch.Tensor, chunk: int = 16384):
    """Forward rendering of grid-space rays (no gradients), ``chunk`` rays at a time."""
    from .render.torch_renderer import render_chunked

    return render_chunked(grid, rays, background, chunk)


def render_background(bg, origins: torch.Tensor, dirs: torch.Tensor, color: torch.Tensor, density: torch.Tensor):
    """(B, 3) unit-cube rays through the MSI, differentiable in ``color`` and ``density``."""
    from .render.background import render_background_torch

    return render_background_torch(bg, origins, dirs, color, density)


class TrainStep:
    """The training step by autograd through :func:`.render.torch_renderer.render_rays`."""

    def dirty(self, rows: torch.Tensor) -> None:
        """Nothing to clear: each call returns fresh gradients."""

    def __call__(self, grid, rays, targets, background, lambda_sparsity: float = 0.0, lambda_beta: float = 0.0):
        from .render.torch_renderer import render_rays
        from .render.transmittance import beta_loss
        from .train.step import StepResult

        density = grid.density.detach().clone().requires_grad_(True)
        sh = grid.sh.detach().clone().requires_grad_(True)
        out = render_rays(grid, rays, background, density, sh, want_sparsity=lambda_sparsity > 0)
        mse = torch.mean((out.rgb - targets) ** 2)
        loss = mse
        if lambda_sparsity > 0:
            loss = loss + lambda_sparsity * out.sparsity
        if lambda_beta > 0:
            loss = loss + lambda_beta * beta_loss(out.log_transmittance)
        loss.backward()
        gd, gs = density.grad, sh.grad
        rows = torch.nonzero((gd != 0) | (gs != 0).any(1)).squeeze(1)
        rgb, log_t = out.rgb.detach(), out.log_transmittance.detach()
        return StepResult(rgb, log_t, float(mse.detach()), gd, gs, rows, out.samples_in_box, out.samples_used)


def color_gradients(grid, rays, background, grad_rgb, density=None, sh=None) -> tuple:
    """``(dL/d density (N,), dL/d SH (N, 27))`` for ``grad_rgb`` = dL/dC (B, 3)."""
    from .render.torch_renderer import render_rays

    density = (grid.density if density is None else density).detach().clone().requires_grad_(True)
    sh = (grid.sh if sh is None else sh).detach().clone().requires_grad_(True)
    out = render_rays(grid, rays, background, density, sh)
    out.rgb.backward(grad_rgb.to(out.rgb.dtype))
    return density.grad, sh.grad


def add_tv_grads_(grid, grad_density, grad_sh, *, weight_density, weight_sh, base_rows, norm=1.0) -> torch.Tensor:
    """Both groups' TV gradients, one :func:`.train.losses.add_tv_grad_` each."""
    from .train.losses import add_tv_grad_

    t1 = add_tv_grad_(grid, grid.density[:, None], grad_density[:, None], weight_density, base_rows, norm)
    t2 = add_tv_grad_(grid, grid.sh, grad_sh, weight_sh, base_rows, norm)
    return torch.cat([t1, t2])


def rmsprop_step_rows(rows, density, grad_density, opt_density, sh, grad_sh, opt_sh, *, lr_density, lr_sh) -> None:
    """Both groups' RMSProp on ``rows``: :meth:`.train.optim.RMSProp.step` on each."""
    mask = torch.zeros(len(density), dtype=torch.bool, device=density.device)
    mask[rows] = True
    opt_density.step(density, grad_density, lr_density, mask)
    opt_sh.step(sh, grad_sh, lr_sh, mask)


class BackgroundStep:
    """The background model's step by autograd and tensor ops: dense
    gradients, TV by tensor ops, a masked update."""

    def __init__(self):
        self.grad_color: torch.Tensor | None = None
        self.grad_density: torch.Tensor | None = None
        self._pending = None

    def render(self, bg, origins: torch.Tensor, dirs: torch.Tensor):
        from .render.background import BackgroundOutput, render_background_torch

        color = bg.color.detach().requires_grad_(True)
        density = bg.density.detach().requires_grad_(True)
        out = render_background_torch(bg, origins, dirs, color, density)
        self._pending = (out.rgb, color, density)
        return BackgroundOutput(out.rgb.detach(), out.log_transmittance.detach())

    def backward(self, grad_rgb: torch.Tensor) -> None:
        if self._pending is None:
            raise RuntimeError("BackgroundStep.backward needs a render first")
        (rgb, color, density), self._pending = self._pending, None
        rgb.backward(grad_rgb.to(rgb.dtype))
        self.grad_color, self.grad_density = color.grad, density.grad

    def add_tv(self, bg, lambda_color: float, lambda_density: float, fraction: float, generator) -> None:
        from .train.background_step import add_background_tv_

        add_background_tv_(bg, self.grad_color, self.grad_density, lambda_color, lambda_density, fraction, generator)

    def update(self, bg, opt_color, opt_density, *, lr_color: float, lr_density: float) -> None:
        from .train.background_step import background_rmsprop_step

        background_rmsprop_step(
            bg, self.grad_color, self.grad_density, opt_color, opt_density, lr_color=lr_color, lr_density=lr_density
        )
        self.grad_color = self.grad_density = None
