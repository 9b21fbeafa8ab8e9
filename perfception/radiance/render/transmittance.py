"""What a ray's foreground leaves behind: transmittance as every renderer
composites it, and the beta loss on it."""

from __future__ import annotations

import torch

from .rays import MAX_OPTICAL_DEPTH


def background_transmittance(log_t: torch.Tensor) -> torch.Tensor:
    """What a ray's foreground leaves for the background: ``exp(log T)``, or 0
    for a ray that stopped early (T below the 1e-7 threshold), as every
    renderer composites it."""
    return torch.where(-log_t > MAX_OPTICAL_DEPTH, torch.zeros_like(log_t), torch.exp(log_t))


def beta_loss(log_transmittance: torch.Tensor) -> torch.Tensor:
    """Plenoxels' beta loss on the foreground transmittance T of each ray,
    ``mean(log T + log(1 - T + 1e-3))``, which pushes T towards 0 or 1.

    It takes ``log T`` (minus the ray's optical depth) rather than T: on an
    opaque ray T = exp(-optical depth) underflows to 0 in float32 and
    ``log(0)`` makes the density gradient NaN; ``log T`` itself stays finite
    and its gradient is exactly -1 per unit of optical depth."""
    t = torch.exp(log_transmittance)
    return torch.mean(log_transmittance + torch.log1p(1e-3 - t))
