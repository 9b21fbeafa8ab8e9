"""Tiny grids and rays for the renderer tests, and a backend's rendering as
an autograd Function (for gradient checks; test-only, so not in the library)."""

import numpy as np
import torch

from perfception.geometry.normalization import Normalization
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
from perfception.radiance.render.backend import Backend
from perfception.radiance.render.rays import GridRays, RayBatch, to_grid_space


def random_grid(r=8, fill=0.4, seed=0, dtype=torch.float32, density_range=(-5.0, 40.0)) -> PlenoxelGrid:
    g = torch.Generator().manual_seed(seed)
    idx = torch.arange(r)
    coords = torch.stack(torch.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    keep = torch.rand(len(coords), generator=g) < fill
    grid = PlenoxelGrid.from_coords(r, coords[keep].numpy(), Normalization(np.zeros(3), 1.0))
    lo, hi = density_range
    dens = (torch.rand(grid.num_voxels, generator=g) * (hi - lo) + lo).to(dtype)
    sh = (torch.randn(grid.num_voxels, 27, generator=g) * 0.3).to(dtype)
    return grid.with_data(dens, sh)


def random_rays(grid, n=40, seed=1, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([0.0, 0.0, -2.5], dtype=torch.float64)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    rays = to_grid_space(RayBatch(o.to(dtype), d.to(dtype)), grid.world_to_grid, grid.resolution)
    bg = torch.rand(n, 3, generator=g, dtype=torch.float64).to(dtype)
    return rays, bg


def as_double(grid: PlenoxelGrid) -> PlenoxelGrid:
    return grid.with_data(grid.density.double(), grid.sh.double())


class BackendRender(torch.autograd.Function):
    """A backend's rendering as an autograd Function (forward: its ``render``;
    backward: its ``color_gradients``, dL/dC given), for gradient checks of
    the seam's two sides."""

    @staticmethod
    def forward(ctx, density, sh, grid: PlenoxelGrid, rays: GridRays, background, backend: str):
        ops = Backend.of(backend, density.device).ops
        out = ops.render(grid.with_data(density, sh), rays, background)
        ctx.save_for_backward(density, sh)
        ctx.grid, ctx.rays, ctx.background, ctx.ops = grid, rays, background, ops
        return out.rgb

    @staticmethod
    def backward(ctx, grad_rgb):
        density, sh = ctx.saved_tensors
        gd, gs = ctx.ops.color_gradients(ctx.grid, ctx.rays, ctx.background, grad_rgb, density, sh)
        return gd, gs, None, None, None, None


def kernel_render(density, sh, grid, rays, background):
    """The kernel's rendering, differentiable in ``density`` and ``sh``."""
    return BackendRender.apply(density, sh, grid, rays, background, "kernel")
