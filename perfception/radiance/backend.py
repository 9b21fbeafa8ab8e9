"""One interface, two implementations of rendering and of the training step.

``backend="kernel"`` is the fused C++/OpenMP CPU kernel (:mod:`.kernel`);
``"torch"`` the vectorised PyTorch path (:mod:`.render_torch`, CPU or CUDA);
``"auto"`` takes the kernel for CPU tensors when it builds, else PyTorch.
Both give the same colours and gradients (to float rounding and the 1e-7
early-termination threshold).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from .grid import BLOCK, PlenoxelGrid
from .kernel import load_kernel
from .losses import beta_loss
from .rays import SIGMA_THRESH, STEP, STOP_THRESH, GridRays
from .render_torch import RenderOutput, render_chunked, render_rays

BACKENDS = ("auto", "kernel", "torch")


def resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "torch" or torch.device(device).type != "cpu":
        return "torch"
    mod = load_kernel()
    if mod is None:
        if backend == "kernel":
            from .kernel import kernel_status

            raise RuntimeError(f"the fused kernel is unavailable: {kernel_status()}")
        return "torch"
    return "kernel"


def union_rows(n: int, *parts: torch.Tensor) -> torch.Tensor:
    """The rows (int64, ascending, each once) in any of ``parts``, rows of an
    (n,) array. A mask over the n voxels, not a sort: for the ~150k rows of a
    128^3 kitchen step ``torch.unique`` took 4-6.5 ms against 1.5-1.8 ms, and
    the fitter takes this union twice a step."""
    mask = torch.zeros(n, dtype=torch.bool, device=parts[0].device if parts else None)
    for p in parts:
        mask[p.to(mask.device)] = True
    return torch.nonzero(mask).squeeze(1)


def _grid_tensors(grid: PlenoxelGrid, density=None, sh=None):
    d = (grid.density if density is None else density).contiguous()
    s = (grid.sh if sh is None else sh).contiguous()
    return grid.links.contiguous(), d, s, grid.cell_occupancy(), grid.block_occupancy()


def render(grid: PlenoxelGrid, rays: GridRays, background: torch.Tensor, backend: str = "auto", chunk: int = 16384) -> RenderOutput:
    """Forward rendering of grid-space rays (no gradients)."""
    which = resolve_backend(backend, grid.device)
    if which == "torch":
        return render_chunked(grid, rays, background, chunk)
    mod = load_kernel()
    links, d, s, cells, blocks = _grid_tensors(grid)
    o = rays.origins.to(d.dtype).contiguous()
    dirs = rays.dirs.to(d.dtype).contiguous()
    bg = background.to(d.dtype).contiguous()
    rgb, log_t, depth, counts = mod.render(o, dirs, bg, links, d, s, cells, blocks, BLOCK, STEP * grid.delta, STEP, SIGMA_THRESH, STOP_THRESH, torch.get_num_threads())
    trans = torch.exp(log_t)
    return RenderOutput(rgb, trans, depth, log_t, int(counts[0]), int(counts[1]))


@dataclass
class StepResult:
    """One training step's forward results and gradients of the loss.

    ``mse`` is the mean over rays and channels; ``grad_density`` (N,) and
    ``grad_sh`` (N, 27) are the gradients of MSE (+ sparsity and beta
    losses) w.r.t. the raw grid values, non-zero only on ``rows`` (int64,
    each voxel the step touched, once)."""

    rgb: torch.Tensor
    mse: float
    grad_density: torch.Tensor
    grad_sh: torch.Tensor
    rows: torch.Tensor
    samples_in_box: int
    samples_used: int


class TrainStep:
    """The fused training step.

    Keeps its buffers between calls: the gradients (zero except on the rows
    the last step wrote, which the kernel clears first), per-thread scratch
    and marks (always left zeroed). A caller that writes more rows into the
    returned gradients (TV) tells :meth:`dirty` so they are cleared too.
    """

    def __init__(self, backend: str = "auto"):
        self.backend = backend
        self._buffers: Optional[tuple] = None
        self._dirty = torch.zeros(0, dtype=torch.int64)

    def _buffers_for(self, n: int, dtype, threads: int):
        b = self._buffers
        if b is None or b[0].shape[0] != n or b[0].dtype != dtype or b[2].shape[0] < threads:
            self._buffers = (
                torch.zeros(n, dtype=dtype),
                torch.zeros(n, 27, dtype=dtype),
                torch.zeros(threads, n * 28, dtype=dtype),
                torch.zeros(threads + 1, n, dtype=torch.uint8),
            )
            self._dirty = torch.zeros(0, dtype=torch.int64)
        return self._buffers

    def dirty(self, rows: torch.Tensor) -> None:
        """Rows of the returned gradients written after the step (cleared next call).
        Only the kernel keeps its gradients between calls; the PyTorch path
        returns fresh ones, so there is nothing to track."""
        if self._buffers is None:
            return
        self._dirty = union_rows(self._buffers[0].shape[0], self._dirty, rows.cpu()).contiguous()

    def __call__(self, grid: PlenoxelGrid, rays: GridRays, targets: torch.Tensor, background: torch.Tensor, lambda_sparsity: float = 0.0, lambda_beta: float = 0.0) -> StepResult:
        which = resolve_backend(self.backend, grid.device)
        if which == "torch":
            return _torch_step(grid, rays, targets, background, lambda_sparsity, lambda_beta)
        mod = load_kernel()
        threads = torch.get_num_threads()
        links, d, s, cells, blocks = _grid_tensors(grid)
        gd, gs, ws, marks = self._buffers_for(len(d), d.dtype, threads)
        rgb, stats, rows = mod.forward_backward(
            rays.origins.to(d.dtype).contiguous(), rays.dirs.to(d.dtype).contiguous(), background.to(d.dtype).contiguous(),
            targets.to(d.dtype).contiguous(), 0, links, d, s, cells, blocks, BLOCK, gd, gs, ws, marks, self._dirty,
            STEP * grid.delta, STEP, SIGMA_THRESH, STOP_THRESH, float(lambda_sparsity), float(lambda_beta), threads,
        )
        self._dirty = rows
        return StepResult(rgb, float(stats[0]) / max(1, 3 * len(rgb)), gd, gs, rows, int(stats[1]), int(stats[2]))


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
    return StepResult(out.rgb.detach(), float(mse.detach()), gd, gs, rows, out.samples_in_box, out.samples_used)


class KernelRender(torch.autograd.Function):
    """The kernel's rendering as an autograd Function (forward: ``render``;
    backward: ``forward_backward`` with dL/dC given), for gradient checks."""

    @staticmethod
    def forward(ctx, density, sh, grid: PlenoxelGrid, rays: GridRays, background):
        mod = load_kernel()
        links, d, s, cells, blocks = _grid_tensors(grid, density, sh)
        rgb, log_t, depth, _ = mod.render(rays.origins.contiguous(), rays.dirs.contiguous(), background.contiguous(), links, d, s, cells, blocks, BLOCK, STEP * grid.delta, STEP, SIGMA_THRESH, STOP_THRESH, torch.get_num_threads())
        ctx.save_for_backward(density, sh)
        ctx.grid, ctx.rays, ctx.background = grid, rays, background
        return rgb

    @staticmethod
    def backward(ctx, grad_rgb):
        density, sh = ctx.saved_tensors
        grid, rays = ctx.grid, ctx.rays
        mod = load_kernel()
        threads = torch.get_num_threads()
        links, d, s, cells, blocks = _grid_tensors(grid, density, sh)
        gd = torch.zeros_like(d)
        gs = torch.zeros_like(s)
        ws = torch.zeros(threads, len(d) * 28, dtype=d.dtype)
        marks = torch.zeros(threads + 1, len(d), dtype=torch.uint8)
        mod.forward_backward(rays.origins.contiguous(), rays.dirs.contiguous(), ctx.background.contiguous(), grad_rgb.contiguous(), 1, links, d, s, cells, blocks, BLOCK, gd, gs, ws, marks, torch.zeros(0, dtype=torch.int64), STEP * grid.delta, STEP, SIGMA_THRESH, STOP_THRESH, 0.0, 0.0, threads)
        return gd, gs, None, None, None
