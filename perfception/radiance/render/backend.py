"""Forward rendering, one interface over two implementations.

``backend="kernel"`` is the fused C++/OpenMP CPU kernel (:mod:`.._kernel`);
``"torch"`` the vectorised PyTorch path (:mod:`.torch_renderer`, CPU or CUDA);
``"auto"`` takes the kernel for CPU tensors when it builds, else PyTorch.
Both give the same colours (to float rounding and the 1e-7
early-termination threshold). The training step over the same kernel is
:mod:`..train.step`; these helpers build the kernel's typed arguments for both.
"""

from __future__ import annotations

import torch

from .._kernel import kernel_for
from ..grid.plenoxel_grid import BLOCK, PlenoxelGrid
from .rays import SIGMA_THRESH, STEP, STOP_THRESH, GridRays
from .torch_renderer import RenderOutput, render_chunked


def resolve_backend(backend: str, device: torch.device) -> str:
    """``"kernel"`` or ``"torch"``: which path ``backend`` takes on ``device``
    (:func:`.._kernel.kernel_for`'s rule)."""
    return "torch" if kernel_for(backend, device) is None else "kernel"


def grid_tensors(mod, grid: PlenoxelGrid, density=None, sh=None):
    """The kernel's view of a grid (``GridTensors``), optionally with other values."""
    t = mod.GridTensors()
    t.links = grid.links.contiguous()
    t.density = (grid.density if density is None else density).contiguous()
    t.sh = (grid.sh if sh is None else sh).contiguous()
    t.cells = grid.cell_occupancy()
    t.blocks = grid.block_occupancy()
    return t


def kernel_options(
    mod, grid: PlenoxelGrid, lambda_sparsity: float = 0.0, lambda_beta: float = 0.0, near_clip: float = 0.0
):
    """The kernel's scalar ``Options`` for a call on ``grid``."""
    op = mod.Options()
    op.near_clip = float(near_clip)
    op.delta, op.step, op.sigma_thresh, op.stop_thresh = STEP * grid.delta, STEP, SIGMA_THRESH, STOP_THRESH
    op.block, op.threads = BLOCK, torch.get_num_threads()
    op.lambda_sparsity, op.lambda_beta = float(lambda_sparsity), float(lambda_beta)
    return op


def ray_tensors(rays: GridRays, background: torch.Tensor, dtype) -> tuple:
    """The rays' origins, directions and background as the kernel takes them."""
    return rays.origins.to(dtype).contiguous(), rays.dirs.to(dtype).contiguous(), background.to(dtype).contiguous()


def render(
    grid: PlenoxelGrid, rays: GridRays, background: torch.Tensor, backend: str = "auto", chunk: int = 16384
) -> RenderOutput:
    """Forward rendering of grid-space rays (no gradients)."""
    mod = kernel_for(backend, grid.device)
    if mod is None:
        return render_chunked(grid, rays, background, chunk)
    rgb, log_t, depth, counts = mod.render(
        *ray_tensors(rays, background, grid.density.dtype),
        grid_tensors(mod, grid),
        kernel_options(mod, grid, near_clip=rays.near_clip),
    )
    trans = torch.exp(log_t)
    return RenderOutput(rgb, trans, depth, log_t, int(counts[0]), int(counts[1]))
