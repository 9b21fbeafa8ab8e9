"""The fused training step (forward + backward of the photometric, sparsity
and beta losses) on either backend, and the step over the background model.

The kernel keeps its gradient buffers between calls (:class:`StepBuffers`);
the PyTorch path returns fresh gradients each call.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._kernel import kernel_for
from ..grid.plenoxel_grid import PlenoxelGrid
from ..render.backend import grid_tensors, kernel_options, ray_tensors
from ..render.background import Background, grid_rays_to_unit
from ..render.rays import GridRays
from ..render.torch_renderer import render_rays
from ..render.transmittance import background_transmittance, beta_loss
from .background_step import BackgroundStep


def union_rows(n: int, *parts: torch.Tensor) -> torch.Tensor:
    """The rows (int64, ascending, each once) in any of ``parts``, rows of an
    (n,) array. A mask over the n voxels, not a sort: for the ~150k rows of a
    128^3 kitchen step ``torch.unique`` took 4-6.5 ms against 1.5-1.8 ms, and
    the fitter takes this union twice a step."""
    mask = torch.zeros(n, dtype=torch.bool, device=parts[0].device if parts else None)
    for p in parts:
        mask[p.to(mask.device)] = True
    return torch.nonzero(mask).squeeze(1)


@dataclass
class StepBuffers:
    """The fused step's outputs and scratch, kept between calls: gradients
    ``grad_density`` (N,) and ``grad_sh`` (N, 27), zero except on
    ``dirty_rows`` (cleared by the next call); per-thread row ``slots``
    (threads, N) int32, always left -1, and row ``marks`` (N,) uint8, always
    left zeroed. (Threads other than the first sum their gradients in
    compact buffers of the rows they touched, kept by the kernel.)"""

    grad_density: torch.Tensor
    grad_sh: torch.Tensor
    slots: torch.Tensor
    marks: torch.Tensor
    dirty_rows: torch.Tensor

    @staticmethod
    def zeros(n: int, dtype, threads: int) -> StepBuffers:
        return StepBuffers(
            torch.zeros(n, dtype=dtype),
            torch.zeros(n, 27, dtype=dtype),
            torch.full((threads, n), -1, dtype=torch.int32),
            torch.zeros(n, dtype=torch.uint8),
            torch.zeros(0, dtype=torch.int64),
        )

    def fits(self, n: int, dtype, threads: int) -> bool:
        return self.grad_density.shape[0] == n and self.grad_density.dtype == dtype and self.slots.shape[0] >= threads

    def for_kernel(self, mod):
        b = mod.StepBuffers()
        b.grad_density, b.grad_sh, b.slots, b.marks, b.dirty_rows = (
            self.grad_density,
            self.grad_sh,
            self.slots,
            self.marks,
            self.dirty_rows,
        )
        return b


@dataclass
class StepResult:
    """One training step's forward results and gradients of the loss.

    ``rgb`` (B, 3) is the colour with the given background composited;
    ``log_transmittance`` (B,) each ray's foreground log T; ``mse`` the mean
    over rays and channels; ``grad_density`` (N,) and ``grad_sh`` (N, 27)
    are the gradients of MSE (+ sparsity and beta losses) w.r.t. the raw
    grid values, non-zero only on ``rows`` (int64, each voxel the step
    touched, once)."""

    rgb: torch.Tensor
    log_transmittance: torch.Tensor
    mse: float
    grad_density: torch.Tensor
    grad_sh: torch.Tensor
    rows: torch.Tensor
    samples_in_box: int
    samples_used: int


class TrainStep:
    """The fused training step.

    Keeps its buffers between calls: the gradients (zero except on the rows
    the last step wrote, which the kernel clears first), per-thread row
    slots and marks (always left as they were). A caller that writes more
    rows into the returned gradients (TV) tells :meth:`dirty` so they are
    cleared too.
    """

    def __init__(self, backend: str = "auto"):
        self.backend = backend
        self._buffers: StepBuffers | None = None

    def dirty(self, rows: torch.Tensor) -> None:
        """Rows of the returned gradients written after the step (cleared next call).
        Only the kernel keeps its gradients between calls; the PyTorch path
        returns fresh ones, so there is nothing to track."""
        if self._buffers is None:
            return
        b = self._buffers
        b.dirty_rows = union_rows(b.grad_density.shape[0], b.dirty_rows, rows.cpu()).contiguous()

    def __call__(
        self,
        grid: PlenoxelGrid,
        rays: GridRays,
        targets: torch.Tensor,
        background: torch.Tensor,
        lambda_sparsity: float = 0.0,
        lambda_beta: float = 0.0,
    ) -> StepResult:
        mod = kernel_for(self.backend, grid.device)
        if mod is None:
            return _torch_step(grid, rays, targets, background, lambda_sparsity, lambda_beta)
        op = kernel_options(mod, grid, lambda_sparsity, lambda_beta, rays.near_clip)
        dtype = grid.density.dtype
        if self._buffers is None or not self._buffers.fits(grid.num_voxels, dtype, op.threads):
            self._buffers = StepBuffers.zeros(grid.num_voxels, dtype, op.threads)
        b = self._buffers
        rgb, stats, rows, log_t = mod.forward_backward(
            *ray_tensors(rays, background, dtype),
            targets.to(dtype).contiguous(),
            mod.Target.COLOR,
            grid_tensors(mod, grid),
            b.for_kernel(mod),
            op,
        )
        b.dirty_rows = rows
        mse = float(stats[0]) / max(1, 3 * len(rgb))
        return StepResult(rgb, log_t, mse, b.grad_density, b.grad_sh, rows, int(stats[1]), int(stats[2]))


def _torch_step(grid, rays, targets, background, lambda_sparsity, lambda_beta) -> StepResult:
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
    return StepResult(
        out.rgb.detach(),
        out.log_transmittance.detach(),
        float(mse.detach()),
        gd,
        gs,
        rows,
        out.samples_in_box,
        out.samples_used,
    )


@dataclass
class CompositeStep:
    """A training step over the background model: the foreground's result
    (None when it was not rendered), the MSE, and the gradients of the loss
    w.r.t. the background's colour (L, H, W, 3) and density (L, H, W)."""

    foreground: object
    mse: float
    grad_color: torch.Tensor
    grad_density: torch.Tensor


def composite_step(
    train_step: TrainStep,
    background_step: BackgroundStep,
    grid: PlenoxelGrid,
    background: Background,
    rays,
    target: torch.Tensor,
    *,
    lambda_sparsity: float = 0.0,
    lambda_beta: float = 0.0,
    foreground: bool = True,
) -> CompositeStep:
    """One step's gradients with the background model: the pixel is
    ``C = C_fg + T_fg B`` (see :mod:`.background`). The background ``B`` is
    rendered by ``background_step``; the foreground step (either backend)
    takes it as its per-ray background, which gives the foreground's
    gradients; the background's are ``dL/dB = dMSE/dC * T_fg`` pushed back
    through ``B`` (left in ``background_step`` for its TV and update).
    Without ``foreground`` the pixel is ``B`` alone (the start of a fit)."""
    unit = grid_rays_to_unit(rays.origins, grid.resolution)
    out = background_step.render(background, unit, rays.dirs)
    n = len(target)
    if not foreground:
        diff = out.rgb - target.to(out.rgb.dtype)
        background_step.backward((2.0 / (3 * n)) * diff)
        mse = float(torch.mean(diff * diff))
        return CompositeStep(None, mse, background_step.grad_color, background_step.grad_density)
    res = train_step(grid, rays, target, out.rgb, lambda_sparsity, lambda_beta)
    left = background_transmittance(res.log_transmittance.to(out.rgb.dtype))
    background_step.backward((2.0 / (3 * n)) * (res.rgb.to(out.rgb.dtype) - target) * left[:, None])
    return CompositeStep(res, res.mse, background_step.grad_color, background_step.grad_density)
