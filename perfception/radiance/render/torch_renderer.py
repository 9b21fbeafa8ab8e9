"""The vectorised PyTorch renderer (CPU and CUDA), differentiable by autograd.

Samples of all rays are packed into one list: generated on the lattice of
:mod:`.rays`, dropped where their cell has no voxel at any corner (empty-space
skipping), interpolated by a custom autograd Function that stores only the
corner rows and weights, and composited with per-ray exclusive cumulative
sums of optical depth (in float64, so long batches stay exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...shapes import check_shape
from ..grid.plenoxel_grid import PlenoxelGrid
from ..grid.sh import SH_DIM, sh_basis
from .rays import MAX_OPTICAL_DEPTH, SIGMA_THRESH, STEP, GridRays


@dataclass(frozen=True)
class RenderOutput:
    """Per-ray results: ``rgb`` (B, 3), foreground transmittance ``transmittance``
    (B,), expected termination ``depth_t`` (B,) in voxels along the ray
    (weights not renormalised), the total optical depth ``log_transmittance``
    (B,), and sample counts."""

    rgb: torch.Tensor
    transmittance: torch.Tensor
    depth_t: torch.Tensor
    log_transmittance: torch.Tensor
    samples_in_box: int
    samples_used: int
    sparsity: torch.Tensor | None = None


class TrilinearGather(torch.autograd.Function):
    """Trilinear gather ``out[s] = sum_c w[s, c] * data[rows[s, c]]`` with a
    scatter backward; autograd on the plain expression would keep an
    (S, 8, C) copy of the data."""

    @staticmethod
    def forward(ctx, data: torch.Tensor, rows: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(rows, weights)
        ctx.n = data.shape[0]
        flat = data.index_select(0, rows.reshape(-1)).view(rows.shape[0], rows.shape[1], data.shape[1])
        return torch.einsum("sc,scd->sd", weights, flat)

    @staticmethod
    def backward(ctx, grad_out):
        rows, weights = ctx.saved_tensors
        g = (weights[..., None] * grad_out[:, None, :]).reshape(-1, grad_out.shape[1])
        grad = grad_out.new_zeros(ctx.n, grad_out.shape[1])
        grad.index_add_(0, rows.reshape(-1), g)
        return grad, None, None


def lattice_samples(rays: GridRays, step: float = STEP, max_samples: int | None = None):
    """(ray index (S,), t (S,)) of every lattice sample inside each ray's range."""
    n = torch.floor((rays.tmax - rays.tmin) / step).to(torch.int64) + 1
    n = torch.where(rays.tmax >= rays.tmin, n, torch.zeros_like(n)).clamp_min(0)
    if max_samples is not None:
        n = n.clamp_max(max_samples)
    total = int(n.sum())
    ray = torch.repeat_interleave(torch.arange(len(n), device=n.device), n)
    start = torch.cumsum(n, 0) - n
    k = torch.arange(total, device=n.device) - start[ray]
    t = rays.tmin[ray] + k.to(rays.tmin.dtype) * step
    return ray, t


def _check_inputs(grid: PlenoxelGrid, rays: GridRays, background, density, sh) -> None:
    n = {"B": len(rays.origins), "N": grid.num_voxels}
    for name, value, shape in (
        ("rays.origins", rays.origins, ("B", 3)),
        ("rays.dirs", rays.dirs, ("B", 3)),
        ("rays.tmin", rays.tmin, ("B",)),
        ("rays.tmax", rays.tmax, ("B",)),
        *((("rays.view_dirs", rays.view_dirs, ("B", 3)),) if rays.view_dirs is not None else ()),
        *((("rays.step_scale", rays.step_scale, ("B",)),) if rays.step_scale is not None else ()),
        ("background", background, ("B", 3)),
        ("density", density, ("N",)),
        ("sh", sh, ("N", SH_DIM * 3)),
    ):
        check_shape("render_rays", name, value, shape, n)


def render_rays(
    grid: PlenoxelGrid,
    rays: GridRays,
    background: torch.Tensor,
    density: torch.Tensor | None = None,
    sh: torch.Tensor | None = None,
    step: float = STEP,
    want_sparsity: bool = False,
) -> RenderOutput:
    """Render grid-space rays; differentiable in ``density`` and ``sh``
    (default: the grid's own tensors).

    Args:
        grid: the voxels (their rows index ``density`` and ``sh``).
        rays: B rays in grid coordinates (:func:`~.rays.to_grid_space`).
        background: (B, 3) colour in [0, 1] behind each ray.
        density: (N,) raw density per voxel row, N = ``grid.num_voxels``.
        sh: (N, 27) SH coefficients, channel-major.
        step: sample spacing in voxels.
        want_sparsity: also return the Cauchy sparsity sum.

    A ray through an 8^3 cube of density 50 and grey SH (colour 0.5) is
    opaque; a ray that misses the grid shows the background:

    >>> import numpy as np, torch
    >>> from perfception.geometry.normalization import Normalization
    >>> from perfception.radiance.render.rays import RayBatch, to_grid_space
    >>> grid = PlenoxelGrid.dense(8, Normalization(np.zeros(3), 1.0), density=50.0)
    >>> rays = RayBatch(torch.tensor([[0.0, 0, -3], [0, 3, -3]]), torch.tensor([[0.0, 0, 1], [0, 0, 1]]))
    >>> out = render_rays(grid, to_grid_space(rays, grid.world_to_grid, 8), torch.ones(2, 3))
    >>> out.rgb.round(decimals=3).tolist()
    [[0.5, 0.5, 0.5], [1.0, 1.0, 1.0]]
    >>> render_rays(grid, to_grid_space(rays, grid.world_to_grid, 8), torch.ones(3, 3))
    Traceback (most recent call last):
    ...
    perfception.shapes.ShapeError: render_rays: background has shape (3, 3), expected (B, 3) with B = 2
    """
    density = grid.density if density is None else density
    sh = grid.sh if sh is None else sh
    _check_inputs(grid, rays, background, density, sh)
    b = len(rays.origins)
    ray, t = lattice_samples(rays, step)
    in_box = len(t)
    pos = rays.origins[ray] + t[:, None] * rays.dirs[ray]
    r = grid.resolution
    p = pos.clamp(0.0, r - 1.0)
    lo = torch.clamp(p.floor().long(), max=r - 2)
    cells = grid.cell_occupancy()
    occupied = cells[lo[:, 0], lo[:, 1], lo[:, 2]].bool()
    ray, t, pos = ray[occupied], t[occupied], pos[occupied]
    used = len(t)
    rows, w = grid.corner_rows(pos)
    present = rows >= 0
    w = w * present.to(w.dtype)
    rows = rows.clamp(min=0)
    sig_raw = TrilinearGather.apply(density[:, None], rows, w)[:, 0]
    live = sig_raw > SIGMA_THRESH
    ray, t, rows, w, sig = ray[live], t[live], rows[live], w[live], sig_raw[live]

    delta = step * grid.delta
    a = sig * (delta if rays.step_scale is None else delta * rays.step_scale[ray])
    excl = _exclusive_optical_depth(a, ray, b)
    # Early termination, as svox2, the kernel and the reference: a sample
    # counts while the transmittance before it is at least STOP_THRESH. Beyond
    # that the colour gradient is negligible, but the beta and sparsity
    # gradients are not (d log T / d sigma is -delta at any depth).
    keep = excl.detach() <= MAX_OPTICAL_DEPTH
    if not bool(keep.all()):
        ray, t, rows, w, sig, a, excl = ray[keep], t[keep], rows[keep], w[keep], sig[keep], a[keep], excl[keep]
    shv = TrilinearGather.apply(sh, rows, w)
    basis = sh_basis(rays.sh_dirs)[ray]
    color = torch.clamp_min((shv.view(-1, 3, SH_DIM) * basis[:, None, :]).sum(-1) + 0.5, 0.0)

    trans = torch.exp(-excl).to(a.dtype)
    weight = trans * (1.0 - torch.exp(-a))
    rgb = torch.zeros(b, 3, dtype=color.dtype, device=color.device).index_add(0, ray, weight[:, None] * color)
    depth = torch.zeros(b, dtype=t.dtype, device=t.device).index_add(0, ray, weight * t)
    total = torch.zeros(b, dtype=a.dtype, device=a.device).index_add(0, ray, a)
    t_final = torch.exp(-total)
    # A stopped ray leaves nothing for the background (svox2).
    stopped = total.detach().to(torch.float64) > MAX_OPTICAL_DEPTH
    rgb = rgb + torch.where(stopped, torch.zeros_like(t_final), t_final)[:, None] * background
    sparsity = torch.log1p(2 * sig * sig).sum() if want_sparsity else None
    return RenderOutput(rgb, t_final, depth, -total, in_box, used, sparsity)


#: The optical depth at which the transmittance falls below STOP_THRESH.


def _exclusive_optical_depth(a: torch.Tensor, ray: torch.Tensor, b: int) -> torch.Tensor:
    """Per sample, the optical depth of the earlier samples of its ray (float64,
    differentiable); ``ray`` is sorted (samples of a ray are consecutive)."""
    a64 = a.to(torch.float64)
    excl = torch.cumsum(a64, 0) - a64
    first = torch.ones(len(ray), dtype=torch.bool, device=ray.device)
    if len(ray) > 1:
        first[1:] = ray[1:] != ray[:-1]
    base = torch.zeros(b, dtype=torch.float64, device=ray.device)
    base[ray[first]] = excl[first]
    return excl - base[ray]


def render_chunked(grid: PlenoxelGrid, rays: GridRays, background: torch.Tensor, chunk: int = 8192) -> RenderOutput:
    """Forward-only rendering in chunks of rays (bounded memory)."""
    outs = []
    with torch.no_grad():
        for s in range(0, len(rays.origins), chunk):
            outs.append(render_rays(grid, rays[s : s + chunk], background[s : s + chunk]))
    return RenderOutput(
        torch.cat([o.rgb for o in outs]),
        torch.cat([o.transmittance for o in outs]),
        torch.cat([o.depth_t for o in outs]),
        torch.cat([o.log_transmittance for o in outs]),
        sum(o.samples_in_box for o in outs),
        sum(o.samples_used for o in outs),
    )
