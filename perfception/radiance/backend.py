"""One interface, two implementations of rendering and of the training step.

``backend="kernel"`` is the fused C++/OpenMP CPU kernel (:mod:`.kernel`);
``"torch"`` the vectorised PyTorch path (:mod:`.render_torch`, CPU or CUDA);
``"auto"`` takes the kernel for CPU tensors when it builds, else PyTorch.
Both give the same colours and gradients (to float rounding and the 1e-7
early-termination threshold).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .background import Background, grid_rays_to_unit
from .background_step import BackgroundStep
from .grid import BLOCK, PlenoxelGrid
from .kernel import kernel_for, load_kernel
from .losses import beta_loss
from .rays import MAX_OPTICAL_DEPTH, SIGMA_THRESH, STEP, STOP_THRESH, GridRays
from .render_torch import RenderOutput, render_chunked, render_rays


def resolve_backend(backend: str, device: torch.device) -> str:
    """``"kernel"`` or ``"torch"``: which path ``backend`` takes on ``device``
    (:func:`.kernel.kernel_for`'s rule)."""
    return "torch" if kernel_for(backend, device) is None else "kernel"


def background_transmittance(log_t: torch.Tensor) -> torch.Tensor:
    """What a ray's foreground leaves for the background: ``exp(log T)``, or 0
    for a ray that stopped early (T below the 1e-7 threshold), as every
    renderer composites it."""
    return torch.where(-log_t > MAX_OPTICAL_DEPTH, torch.zeros_like(log_t), torch.exp(log_t))


def union_rows(n: int, *parts: torch.Tensor) -> torch.Tensor:
    """The rows (int64, ascending, each once) in any of ``parts``, rows of an
    (n,) array. A mask over the n voxels, not a sort: for the ~150k rows of a
    128^3 kitchen step ``torch.unique`` took 4-6.5 ms against 1.5-1.8 ms, and
    the fitter takes this union twice a step."""
    mask = torch.zeros(n, dtype=torch.bool, device=parts[0].device if parts else None)
    for p in parts:
        mask[p.to(mask.device)] = True
    return torch.nonzero(mask).squeeze(1)


def _grid_tensors(mod, grid: PlenoxelGrid, density=None, sh=None):
    """The kernel's view of a grid (``GridTensors``), optionally with other values."""
    t = mod.GridTensors()
    t.links = grid.links.contiguous()
    t.density = (grid.density if density is None else density).contiguous()
    t.sh = (grid.sh if sh is None else sh).contiguous()
    t.cells = grid.cell_occupancy()
    t.blocks = grid.block_occupancy()
    return t


def _options(mod, grid: PlenoxelGrid, lambda_sparsity: float = 0.0, lambda_beta: float = 0.0, near_clip: float = 0.0):
    """The kernel's scalar ``Options`` for a call on ``grid``."""
    op = mod.Options()
    op.near_clip = float(near_clip)
    op.delta, op.step, op.sigma_thresh, op.stop_thresh = STEP * grid.delta, STEP, SIGMA_THRESH, STOP_THRESH
    op.block, op.threads = BLOCK, torch.get_num_threads()
    op.lambda_sparsity, op.lambda_beta = float(lambda_sparsity), float(lambda_beta)
    return op


def _ray_tensors(rays: GridRays, background: torch.Tensor, dtype) -> tuple:
    return rays.origins.to(dtype).contiguous(), rays.dirs.to(dtype).contiguous(), background.to(dtype).contiguous()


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


def render(
    grid: PlenoxelGrid, rays: GridRays, background: torch.Tensor, backend: str = "auto", chunk: int = 16384
) -> RenderOutput:
    """Forward rendering of grid-space rays (no gradients)."""
    mod = kernel_for(backend, grid.device)
    if mod is None:
        return render_chunked(grid, rays, background, chunk)
    rgb, log_t, depth, counts = mod.render(
        *_ray_tensors(rays, background, grid.density.dtype),
        _grid_tensors(mod, grid),
        _options(mod, grid, near_clip=rays.near_clip),
    )
    trans = torch.exp(log_t)
    return RenderOutput(rgb, trans, depth, log_t, int(counts[0]), int(counts[1]))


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
        op = _options(mod, grid, lambda_sparsity, lambda_beta, rays.near_clip)
        dtype = grid.density.dtype
        if self._buffers is None or not self._buffers.fits(grid.num_voxels, dtype, op.threads):
            self._buffers = StepBuffers.zeros(grid.num_voxels, dtype, op.threads)
        b = self._buffers
        rgb, stats, rows, log_t = mod.forward_backward(
            *_ray_tensors(rays, background, dtype),
            targets.to(dtype).contiguous(),
            mod.Target.COLOR,
            _grid_tensors(mod, grid),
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


class KernelRender(torch.autograd.Function):
    """The kernel's rendering as an autograd Function (forward: ``render``;
    backward: ``forward_backward`` with dL/dC given), for gradient checks."""

    @staticmethod
    def forward(ctx, density, sh, grid: PlenoxelGrid, rays: GridRays, background):
        mod = load_kernel()
        rgb, _, _, _ = mod.render(
            *_ray_tensors(rays, background, density.dtype),
            _grid_tensors(mod, grid, density, sh),
            _options(mod, grid, near_clip=rays.near_clip),
        )
        ctx.save_for_backward(density, sh)
        ctx.grid, ctx.rays, ctx.background = grid, rays, background
        return rgb

    @staticmethod
    def backward(ctx, grad_rgb):
        density, sh = ctx.saved_tensors
        mod = load_kernel()
        op = _options(mod, ctx.grid, near_clip=ctx.rays.near_clip)
        b = StepBuffers.zeros(len(density), density.dtype, op.threads)
        mod.forward_backward(
            *_ray_tensors(ctx.rays, ctx.background, density.dtype),
            grad_rgb.contiguous(),
            mod.Target.GRAD_COLOR,
            _grid_tensors(mod, ctx.grid, density, sh),
            b.for_kernel(mod),
            op,
        )
        return b.grad_density, b.grad_sh, None, None, None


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
