"""The training step (forward + backward of the photometric, sparsity and
beta losses) on either backend, and the step over the background model."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..grid.plenoxel_grid import PlenoxelGrid
from ..render.backend import Backend
from ..render.background import Background, grid_rays_to_unit
from ..render.rays import GridRays
from ..render.transmittance import background_transmittance
from .background_step import BackgroundStep


def union_rows(n: int, *parts: torch.Tensor) -> torch.Tensor:
    """The rows (int64, ascending, each once) in any of ``parts``, rows of an
    (n,) array. A mask over the n voxels, not a sort (``torch.unique`` sorts
    the ~150k rows of a kitchen step, and the fitter takes this union twice
    a step)."""
    mask = torch.zeros(n, dtype=torch.bool, device=parts[0].device if parts else None)
    for p in parts:
        mask[p.to(mask.device)] = True
    return torch.nonzero(mask).squeeze(1)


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
    """The fused training step on a backend (:class:`~..render.backend.Backend`,
    or its name, resolved at the first call for the grid's device).

    On the kernel its gradients are buffers kept between calls, zero except
    on the rows the last step wrote (cleared by the next call); a caller that
    writes more rows into them (TV) names them with :meth:`dirty`. The
    PyTorch path returns fresh gradients each call.
    """

    def __init__(self, backend: str = "auto"):
        self.backend = backend
        self._impl = None

    def dirty(self, rows: torch.Tensor) -> None:
        """Rows of the returned gradients written after the step (cleared next call)."""
        if self._impl is not None:
            self._impl.dirty(rows)

    def __call__(
        self,
        grid: PlenoxelGrid,
        rays: GridRays,
        targets: torch.Tensor,
        background: torch.Tensor,
        lambda_sparsity: float = 0.0,
        lambda_beta: float = 0.0,
    ) -> StepResult:
        if self._impl is None:
            self.backend = Backend.of(self.backend, grid.device)
            self._impl = self.backend.ops.TrainStep()
        return self._impl(grid, rays, targets, background, lambda_sparsity, lambda_beta)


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
