"""Regularisers whose gradients are added straight into the gradient buffers.

Total variation follows svox2's sparse TV: each step a random share of the
voxels is the base of a forward difference to its +x, +y and +z neighbours
(an empty neighbour reads 0), per channel ``sqrt(1e-9 + dx^2 + dy^2 + dz^2)``,
differences scaled by R / 256, and the sum divided by the number of cells
drawn. svox2 draws ``fraction * R^3`` cells among all cells, most of them
empty on a sparse grid; we draw ``fraction * N`` among the N allocated
voxels (about the same non-empty terms) and divide by ``fraction * R^3`` as
svox2 does, so the weights mean the same.
"""

from __future__ import annotations

import torch

from ..grid.plenoxel_grid import PlenoxelGrid


def tv_terms(grid: PlenoxelGrid, values: torch.Tensor, base_rows: torch.Tensor):
    """Rows of the +x/+y/+z neighbours of ``base_rows`` (-1 where empty) and
    the forward differences (M, 3, C) of ``values`` (N, C)."""
    r = grid.resolution
    c = grid.coords[base_rows]
    nbr = []
    for axis in range(3):
        q = c.clone()
        q[:, axis] += 1
        inside = q[:, axis] < r
        q = q.clamp_max(r - 1)
        rows = grid.links[q[:, 0], q[:, 1], q[:, 2]].long()
        nbr.append(torch.where(inside, rows, torch.full_like(rows, -1)))
    nbr = torch.stack(nbr, 1)
    v0 = values[base_rows]
    vn = torch.where((nbr >= 0)[..., None], values[nbr.clamp(min=0)], torch.zeros((), dtype=values.dtype))
    return nbr, vn - v0[:, None, :]


def tv_loss(grid: PlenoxelGrid, values: torch.Tensor, base_rows: torch.Tensor, norm: float = 1.0) -> torch.Tensor:
    """The TV value whose gradient :func:`add_tv_grad_` adds (differentiable):
    ``(R / 256) / norm * sum over sampled voxels and channels of
    sqrt(1e-9 + |d|^2)`` (svox2 scales the differences once, outside the root)."""
    _, diff = tv_terms(grid, values, base_rows)
    s = grid.resolution / 256.0
    return s / norm * torch.sqrt(1e-9 + (diff**2).sum(1)).sum()


def tv_norm(grid: PlenoxelGrid, fraction: float) -> float:
    """svox2's divisor: the number of cells its sparse TV draws (``fraction * R^3``)."""
    return max(1.0, fraction * grid.resolution**3)


def add_tv_grad_(
    grid: PlenoxelGrid,
    values: torch.Tensor,
    grad: torch.Tensor,
    weight: float,
    base_rows: torch.Tensor,
    norm: float = 1.0,
) -> torch.Tensor:
    """Add ``weight / norm`` x the TV gradient at the sampled voxels into
    ``grad`` (svox2's formula); returns the rows written (with repeats)."""
    if weight == 0 or len(base_rows) == 0:
        return torch.zeros(0, dtype=torch.int64, device=grad.device)
    nbr, diff = tv_terms(grid, values, base_rows)
    s = grid.resolution / 256.0
    idelta = (weight / norm) / torch.sqrt(1e-9 + (diff**2).sum(1))  # (M, C)
    contrib = diff * s * idelta[:, None, :]  # to each neighbour
    grad.index_add_(0, base_rows, -contrib.sum(1))
    for axis in range(3):
        ok = nbr[:, axis] >= 0
        grad.index_add_(0, nbr[ok, axis], contrib[ok, axis])
    return torch.cat([base_rows, nbr[nbr >= 0]])


def add_tv_grads_(
    grid: PlenoxelGrid,
    grad_density: torch.Tensor,
    grad_sh: torch.Tensor,
    *,
    weight_density: float,
    weight_sh: float,
    base_rows: torch.Tensor,
    norm: float = 1.0,
    backend: str = "auto",
) -> torch.Tensor:
    """The TV gradients of both groups (:func:`add_tv_grad_` on density and on
    SH, the same ``base_rows``) added into ``grad_density`` (N,) and
    ``grad_sh`` (N, 27); returns the rows written (with repeats). On CPU the
    fused kernel does both in one loop: the PyTorch path's many small
    (M, 3, 27) broadcasts cost more than the arithmetic."""
    from ..render.backend import Backend

    ops = Backend.of(backend, grad_density.device).ops
    return ops.add_tv_grads_(
        grid,
        grad_density,
        grad_sh,
        weight_density=weight_density,
        weight_sh=weight_sh,
        base_rows=base_rows,
        norm=norm,
    )


def sample_tv_rows(grid: PlenoxelGrid, fraction: float, generator: torch.Generator) -> torch.Tensor:
    n = grid.num_voxels
    m = max(1, int(round(fraction * n)))
    return torch.randint(0, n, (m,), generator=generator).to(grid.device)
