"""The background model of object-centric scenes: svox2's multi-sphere image
(MSI, the "lumisphere" PeRFception uses), in PyTorch (CPU and CUDA).

Outside the unit sphere around the foreground grid, ``L`` concentric shells
hold equirectangular images of ``H x W`` texels (``W = 2H``), each texel a
degree-0 colour coefficient ``c`` (3) and a raw density (1). A ray from
``o`` along the unit direction ``d`` (both in the unit-cube frame of the
grid: ``unit = (world - center) / radius``) is sampled where it leaves the
sample spheres of radius ``r_i = n / (n - i - 0.5)``, ``n = L / STEP + 2``
(from about 1.015 to 68 for 16 layers); spheres inside the ray's entry
radius ``max(1, |o x d| + 1e-3)`` and intersections behind the camera are
skipped. At each sample the MSI is read trilinearly: longitude (wrapping)
and latitude of the unit vector to the sample, and the layer coordinate
``(1 - 1/r) L - 0.5``, so the layers are spread evenly in ``1/r``. The
colour is ``max(0, C0 c + 0.5)``, the density passes through ReLU, and the
optical depth of a sample is ``sigma (1/r_prev - 1/r) BACKGROUND_DELTA``.

The background is composited by itself, from transmittance 1:
``B = sum_i T_i alpha_i colour_i + T_L * brightness`` (what is left after
the last shell gets ``brightness``, 0.5 in the paper); the full pixel is
``C = C_fg + T_fg * B``. svox2 starts the background's march from the
foreground's leftover transmittance instead; the two differ only through
the early stop at ``T < 1e-7`` (by less than 1e-7). This form lets every
foreground renderer (reference, PyTorch, fused kernel) take ``B`` as its
per-ray background, and gives the three render modes of one call:
composite ``C``, foreground only (``C_fg``, alpha ``1 - T_fg``) and
background only (``B``).

Equirectangular axes: longitude ``atan2(y, x)`` of the unit-cube frame
(texel column ``(lon / 2pi + 0.5) W - 0.5``), latitude ``asin(z)`` (row
``(0.5 - lat / pi) H - 0.5``, row 0 at +z). For object scenes normalised
by :func:`~perfception.geometry.normalization` the mean camera up
is +z, so rows are the scene's elevations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..grid.sh import C0
from .rays import MAX_OPTICAL_DEPTH, STEP
from .torch_renderer import TrilinearGather

#: Scale of the background's optical depth per unit of 1/r: svox2's world
#: step at 256^3 (``STEP * 2 / 256``). svox2 uses the current foreground
#: grid's step, so its background thins when the grid is upsampled; here a
#: density means the same at every foreground resolution, and the
#: reference's learning rates (3 -> 3e-3) keep their scale.
BACKGROUND_DELTA = STEP * 2.0 / 256.0
#: Transmittance below which the background's march stops (as the foreground's).


@dataclass
class Background:
    """A multi-sphere image.

    Attributes:
        color: (L, H, W, 3) float32 degree-0 colour coefficients (colour = max(0, C0 c + 0.5)).
        density: (L, H, W) float32 raw density (ReLU when rendering).
        active: (L, H, W) bool, False for texels dropped as empty (they read
            as zero and are never updated); all True until the first upsample.
        brightness: the colour behind the last shell.
    """

    color: torch.Tensor
    density: torch.Tensor
    active: torch.Tensor
    brightness: float = 0.5
    _cache: dict = field(default_factory=dict, repr=False)

    @staticmethod
    def empty(nlayers: int, height: int, density: float = 0.1, brightness: float = 0.5, device="cpu") -> Background:
        """Grey (coefficient 0, colour 0.5), ``density`` everywhere, every texel active."""
        if nlayers < 2 or height < 2:
            raise ValueError(f"a background needs at least 2 layers and 2 rows, got {nlayers} x {height}")
        shape = (nlayers, height, 2 * height)
        return Background(
            torch.zeros(*shape, 3, device=device),
            torch.full(shape, float(density), device=device),
            torch.ones(shape, dtype=torch.bool, device=device),
            float(brightness),
        )

    @property
    def nlayers(self) -> int:
        return int(self.density.shape[0])

    @property
    def height(self) -> int:
        return int(self.density.shape[1])

    @property
    def width(self) -> int:
        return int(self.density.shape[2])

    @property
    def num_texels(self) -> int:
        return int(self.density.numel())

    def to(self, device) -> Background:
        return Background(self.color.to(device), self.density.to(device), self.active.to(device), self.brightness)

    def with_data(self, color: torch.Tensor, density: torch.Tensor) -> Background:
        return Background(color, density, self.active, self.brightness)

    def drop_below(self, threshold: float) -> Background:
        """Texels of density below ``threshold`` dropped (svox2's
        ``sparsify_background`` at the first upsample)."""
        active = self.active & (self.density >= threshold)
        return Background(
            torch.where(active[..., None], self.color, torch.zeros_like(self.color)),
            torch.where(active, self.density, torch.zeros_like(self.density)),
            active,
            self.brightness,
        )


def sample_radii(nlayers: int, step: float = STEP) -> torch.Tensor:
    """(n,) float64 radii of the sample spheres, ``n = nlayers / step + 2``, ascending."""
    n = int(nlayers / step) + 2
    i = torch.arange(n, dtype=torch.float64)
    return n / (n - i - 0.5)


@dataclass(frozen=True)
class BackgroundSamples:
    """Where the rays meet the sample spheres: (B, S) texel coordinates
    (column, row, layer; fractional), optical-depth weights ``dinv``
    (``1/r_prev - 1/r``, 0 where a sphere is skipped) and ``valid``."""

    x: torch.Tensor
    y: torch.Tensor
    z: torch.Tensor
    dinv: torch.Tensor
    valid: torch.Tensor


def background_samples(origins: torch.Tensor, dirs: torch.Tensor, bg: Background) -> BackgroundSamples:
    """The samples of (B, 3) unit-cube origins and unit directions."""
    dt = origins.dtype
    radii = sample_radii(bg.nlayers).to(device=origins.device, dtype=dt)  # (S,)
    b = (origins * dirs).sum(1, keepdim=True)  # (B, 1)
    oo = (origins * origins).sum(1, keepdim=True)
    perp = torch.linalg.cross(origins, dirs, dim=1).norm(dim=1, keepdim=True)
    inner = torch.clamp_min(perp + 1e-3, 1.0)
    disc = (b * b - oo + radii[None] ** 2).clamp_min(0.0)
    t = -b + torch.sqrt(disc)  # the far intersection
    valid = (radii[None] >= inner) & (t > 0)
    pos = origins[:, None, :] + t[..., None] * dirs[:, None, :]  # (B, S, 3)
    unit = pos / radii[None, :, None]
    lon = torch.atan2(unit[..., 1], unit[..., 0])
    lat = torch.asin(unit[..., 2].clamp(-1.0, 1.0))
    x = (lon / (2 * math.pi) + 0.5) * bg.width - 0.5
    y = ((0.5 - lat / math.pi) * bg.height - 0.5).clamp(0.0, bg.height - 1.0)
    z = ((1.0 - 1.0 / radii[None]) * bg.nlayers - 0.5).clamp(0.0, bg.nlayers - 1.0).expand_as(x)
    # The valid spheres are a suffix (both conditions hold from some radius
    # on), so the previous 1/r of a valid sample is its predecessor's, or
    # 1/inner for the first.
    invr = (1.0 / radii[None]).expand_as(t)
    prev_valid = torch.cat([torch.zeros_like(valid[:, :1]), valid[:, :-1]], dim=1)
    prev = torch.where(prev_valid, torch.cat([1.0 / inner, invr[:, :-1]], dim=1), 1.0 / inner)
    dinv = torch.where(valid, prev - invr, torch.zeros_like(invr))
    return BackgroundSamples(x, y, z, dinv, valid)


def _corners(s: BackgroundSamples, bg: Background):
    """The 8 texel indices (B, S, 8) and trilinear weights (B, S, 8) of each sample."""
    x0 = torch.floor(s.x)
    fx = s.x - x0
    y0 = torch.clamp(torch.floor(s.y), max=bg.height - 2)
    fy = s.y - y0
    z0 = torch.clamp(torch.floor(s.z), max=bg.nlayers - 2)
    fz = s.z - z0
    x0, y0, z0 = x0.long(), y0.long(), z0.long()
    idx, wts = [], []
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                xi = torch.remainder(x0 + dx, bg.width)
                idx.append(((z0 + dz) * bg.height + (y0 + dy)) * bg.width + xi)
                wts.append((fx if dx else 1 - fx) * (fy if dy else 1 - fy) * (fz if dz else 1 - fz))
    return torch.stack(idx, -1), torch.stack(wts, -1)


@dataclass(frozen=True)
class BackgroundOutput:
    """Per ray: ``rgb`` (B, 3) = the background's colour with the
    brightness behind it, and ``log_transmittance`` (B,), the log of what
    reaches the brightness (minus the background's optical depth)."""

    rgb: torch.Tensor
    log_transmittance: torch.Tensor


def render_background(
    bg: Background,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    color: torch.Tensor | None = None,
    density: torch.Tensor | None = None,
    backend: str = "auto",
) -> BackgroundOutput:
    """Render (B, 3) unit-cube rays through the MSI; differentiable in
    ``color`` (L, H, W, 3) and ``density`` (L, H, W) (default: ``bg``'s).
    ``backend``: ``kernel`` (the fused CPU kernel), ``torch`` (below, CPU or
    CUDA) or ``auto`` (the kernel for CPU tensors when it builds)."""
    color = bg.color if color is None else color
    density = bg.density if density is None else density
    from .backend import Backend

    return Backend.of(backend, density.device).ops.render_background(bg, origins, dirs, color, density)


def render_background_torch(bg: Background, origins, dirs, color, density) -> BackgroundOutput:
    """The PyTorch background renderer (CPU or CUDA; autograd through ``color`` and ``density``)."""
    s = background_samples(origins, dirs, bg)
    idx, w = _corners(s, bg)
    b, n = s.x.shape
    rows = idx.reshape(b * n, 8)
    # Dropped texels read zero: their corner weights are zeroed, which keeps
    # every full-size array out of the step (the gathers touch only the
    # samples' corners; their backward scatters into those rows only).
    w = (w * bg.active.reshape(-1)[rows].view(b, n, 8)).to(density.dtype).reshape(b * n, 8)
    sigma = torch.relu(TrilinearGather.apply(density.reshape(-1, 1), rows, w)).view(b, n)
    coeff = TrilinearGather.apply(color.reshape(-1, 3), rows, w).view(b, n, 3)
    rgb_s = torch.clamp_min(C0 * coeff + 0.5, 0.0)
    a = sigma * s.dinv * BACKGROUND_DELTA
    excl = torch.cumsum(a, 1) - a
    keep = (excl.detach() <= MAX_OPTICAL_DEPTH) & s.valid
    a = torch.where(keep, a, torch.zeros_like(a))
    excl = torch.cumsum(a, 1) - a
    weight = torch.exp(-excl) * (1 - torch.exp(-a))
    total = a.sum(1)
    rgb = (weight[..., None] * rgb_s).sum(1) + torch.exp(-total)[:, None] * bg.brightness
    return BackgroundOutput(rgb, -total)


def grid_rays_to_unit(origins: torch.Tensor, resolution: int) -> torch.Tensor:
    """Grid-space origins (voxel centres at integers) -> the unit-cube frame."""
    return (origins + 0.5) * (2.0 / resolution) - 1.0
