"""The slow, obviously correct renderer: one ray at a time, one sample at a
time, float64, following the paper's Eq. 1 and svox2's rules literally.
Tests compare both fast paths against it; autograd through it gives
reference gradients, of the colours and of the training loss (MSE, Cauchy
sparsity and beta, :func:`reference_loss`). Only for tiny grids."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..grid.plenoxel_grid import PlenoxelGrid
from ..grid.sh import C0, SH_DIM, sh_basis
from .background import BACKGROUND_DELTA, Background, sample_radii
from .rays import SIGMA_THRESH, STEP, STOP_THRESH, GridRays
from .transmittance import beta_loss


@dataclass(frozen=True)
class ReferenceOutput:
    """Per-ray float64 results: ``rgb`` (B, 3), the foreground optical depth
    as ``log_transmittance`` (B,) (its log, never through ``exp``), and
    ``sparsity``, the sum of ``log(1 + 2 sigma^2)`` over every sample that
    contributed (sigma above threshold, before the ray stopped)."""

    rgb: torch.Tensor
    log_transmittance: torch.Tensor
    sparsity: torch.Tensor

    @property
    def transmittance(self) -> torch.Tensor:
        return torch.exp(self.log_transmittance)


def _trilerp(links: torch.Tensor, data: torch.Tensor, pos: list, r: int) -> torch.Tensor:
    """Trilinear value at one grid position (clamped to [0, R-1]); empty corners read 0."""
    p = [min(max(v, 0.0), r - 1.0) for v in pos]
    lo = [min(int(math.floor(v)), r - 2) for v in p]
    f = [v - l for v, l in zip(p, lo)]
    out = torch.zeros(data.shape[1:], dtype=data.dtype)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                row = int(links[lo[0] + i, lo[1] + j, lo[2] + k])
                if row < 0:
                    continue
                wgt = (f[0] if i else 1 - f[0]) * (f[1] if j else 1 - f[1]) * (f[2] if k else 1 - f[2])
                out = out + wgt * data[row]
    return out


def render_ray(
    grid: PlenoxelGrid,
    density: torch.Tensor,
    sh: torch.Tensor,
    origin,
    direction,
    tmin: float,
    tmax: float,
    background,
    step: float = STEP,
    view_dir=None,
    step_scale: float = 1.0,
):
    """One ray: returns (rgb (3,), log transmittance (), sparsity sum ()) as
    float64 tensors. ``view_dir`` and ``step_scale``: a box grid's
    (:class:`~.rays.GridRays`); by default the grid direction and 1."""
    r = grid.resolution
    delta = step * grid.delta * step_scale
    d = torch.as_tensor(direction if view_dir is None else view_dir, dtype=torch.float64)
    basis = sh_basis(d[None])[0]
    rgb = torch.zeros(3, dtype=torch.float64)
    log_t = torch.zeros((), dtype=torch.float64)
    sparsity = torch.zeros((), dtype=torch.float64)
    stopped = False
    t = tmin
    while t <= tmax:
        pos = [float(origin[i]) + t * float(direction[i]) for i in range(3)]
        sig = _trilerp(grid.links, density[:, None], pos, r)[0]
        if sig > SIGMA_THRESH:
            coeffs = _trilerp(grid.links, sh, pos, r).view(3, SH_DIM)
            color = torch.clamp_min((coeffs * basis).sum(-1) + 0.5, 0.0)
            alpha = 1 - torch.exp(-sig * delta)
            rgb = rgb + torch.exp(log_t) * alpha * color
            log_t = log_t - sig * delta
            sparsity = sparsity + torch.log1p(2 * sig * sig)
            if torch.exp(log_t) < STOP_THRESH:
                stopped = True
                break
        t += step
    trans = torch.zeros((), dtype=torch.float64) if stopped else torch.exp(log_t)
    return rgb + trans * torch.as_tensor(background, dtype=torch.float64), log_t, sparsity


def render_rays_reference(
    grid: PlenoxelGrid, rays: GridRays, background: torch.Tensor, density=None, sh=None, step: float = STEP
) -> ReferenceOutput:
    """All rays, one by one, in float64."""
    density = grid.density.double() if density is None else density
    sh = grid.sh.double() if sh is None else sh
    out, log_t, sparsity = [], [], []
    for i in range(len(rays.origins)):
        c, lt, sp = render_ray(
            grid,
            density,
            sh,
            rays.origins[i].double().tolist(),
            rays.dirs[i].double().tolist(),
            float(rays.tmin[i]),
            float(rays.tmax[i]),
            background[i],
            step,
            None if rays.view_dirs is None else rays.view_dirs[i].double().tolist(),
            1.0 if rays.step_scale is None else float(rays.step_scale[i]),
        )
        out.append(c)
        log_t.append(lt)
        sparsity.append(sp)
    return ReferenceOutput(torch.stack(out), torch.stack(log_t), torch.stack(sparsity).sum())


def reference_loss(
    out: ReferenceOutput, target: torch.Tensor, lambda_sparsity: float = 0.0, lambda_beta: float = 0.0
) -> torch.Tensor:
    """The training step's loss, literally: MSE over rays and channels, plus
    ``lambda_sparsity`` x the sparsity sum, plus ``lambda_beta`` x the mean
    beta loss of the foreground transmittance (:func:`.losses.beta_loss`)."""
    loss = torch.mean((out.rgb - target.double()) ** 2)
    return loss + lambda_sparsity * out.sparsity + lambda_beta * beta_loss(out.log_transmittance)


def _bg_trilerp(data: torch.Tensor, active: torch.Tensor, x: float, y: float, z: float) -> torch.Tensor:
    """Trilinear MSI value at texel coordinates (x wraps, y and z clamped); inactive texels read 0."""
    n_layers, h, w = active.shape
    x0, y0, z0 = math.floor(x), min(math.floor(y), h - 2), min(math.floor(z), n_layers - 2)
    fx, fy, fz = x - x0, y - y0, z - z0
    out = torch.zeros(data.shape[3:], dtype=data.dtype)
    for k in (0, 1):
        for j in (0, 1):
            for i in (0, 1):
                xi = (x0 + i) % w
                if not bool(active[z0 + k, y0 + j, xi]):
                    continue
                wgt = (fx if i else 1 - fx) * (fy if j else 1 - fy) * (fz if k else 1 - fz)
                out = out + wgt * data[z0 + k, y0 + j, xi]
    return out


def render_background_ray(bg: Background, color: torch.Tensor, density: torch.Tensor, origin, direction):
    """One unit-cube ray through the MSI, literally as the module docstring of
    :mod:`.background` says: returns (rgb (3,), log transmittance ()) in float64."""
    n_layers, h, w = bg.nlayers, bg.height, bg.width
    o = [float(v) for v in origin]
    d = [float(v) for v in direction]
    b = sum(o[i] * d[i] for i in range(3))
    oo = sum(v * v for v in o)
    cross = [o[1] * d[2] - o[2] * d[1], o[2] * d[0] - o[0] * d[2], o[0] * d[1] - o[1] * d[0]]
    inner = max(math.sqrt(sum(v * v for v in cross)) + 1e-3, 1.0)
    invr_last = 1.0 / inner
    rgb = torch.zeros(3, dtype=torch.float64)
    log_t = torch.zeros((), dtype=torch.float64)
    for r in sample_radii(n_layers).tolist():
        if r < inner:
            continue
        t = -b + math.sqrt(max(b * b - oo + r * r, 0.0))
        if t <= 0:
            continue
        u = [(o[i] + t * d[i]) / r for i in range(3)]
        x = (math.atan2(u[1], u[0]) / (2 * math.pi) + 0.5) * w - 0.5
        y = min(max((0.5 - math.asin(min(max(u[2], -1.0), 1.0)) / math.pi) * h - 0.5, 0.0), h - 1.0)
        z = min(max((1.0 - 1.0 / r) * n_layers - 0.5, 0.0), n_layers - 1.0)
        sig = torch.relu(_bg_trilerp(density[..., None], bg.active, x, y, z)[0])
        pcnt = (invr_last - 1.0 / r) * BACKGROUND_DELTA
        invr_last = 1.0 / r
        if sig > 0:
            col = torch.clamp_min(C0 * _bg_trilerp(color, bg.active, x, y, z) + 0.5, 0.0)
            alpha = 1 - torch.exp(-sig * pcnt)
            rgb = rgb + torch.exp(log_t) * alpha * col
            log_t = log_t - sig * pcnt
            if torch.exp(log_t) < STOP_THRESH:
                break
    return rgb + torch.exp(log_t) * bg.brightness, log_t


def render_background_reference(bg: Background, origins, dirs, color=None, density=None) -> tuple:
    """(B, 3) unit-cube rays one by one: (rgb (B, 3), log transmittance (B,)), float64."""
    color = bg.color.double() if color is None else color
    density = bg.density.double() if density is None else density
    outs = [
        render_background_ray(bg, color, density, origins[i].tolist(), dirs[i].tolist()) for i in range(len(origins))
    ]
    return torch.stack([c for c, _ in outs]), torch.stack([lt for _, lt in outs])
