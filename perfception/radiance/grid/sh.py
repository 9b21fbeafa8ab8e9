"""Real spherical harmonics of degree 2 (9 per colour channel), svox2's basis.

``Y(d) = [C0, -C1 y, C1 z, -C1 x, C2a xy, C2b yz, C2c (2z^2 - x^2 - y^2), C2d xz, C2e (x^2 - y^2)]``
for a unit world-space view direction ``d = (x, y, z)`` (the direction the
ray travels). SH coefficients are stored channel-major: R0..R8, G0..G8, B0..B8.
Colour = max(0, sum_k c_k Y_k(d) + 0.5).
"""

from __future__ import annotations

import torch

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_DIM = 9
SH_CHANNELS = 27


def sh_basis(dirs: torch.Tensor) -> torch.Tensor:
    """(N, 3) unit directions -> (N, 9) basis values."""
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    return torch.stack(
        [
            torch.full_like(x, C0),
            -C1 * y,
            C1 * z,
            -C1 * x,
            C2[0] * x * y,
            C2[1] * y * z,
            C2[2] * (2 * z * z - x * x - y * y),
            C2[3] * x * z,
            C2[4] * (x * x - y * y),
        ],
        1,
    )


def rgb_to_sh_dc(rgb: torch.Tensor) -> torch.Tensor:
    """The (N, 27) coefficients of a view-independent colour (DC terms only)."""
    out = torch.zeros(rgb.shape[0], SH_CHANNELS, dtype=rgb.dtype, device=rgb.device)
    out[:, 0::SH_DIM] = (rgb - 0.5) / C0
    return out


def sh_rotation(rotation) -> torch.Tensor:
    """The (9, 9) matrix ``M`` that re-expresses degree-2 SH coefficients of
    directions ``d`` as coefficients of the turned directions ``rotation @ d``:
    ``(M c) . Y(rotation @ d) = c . Y(d)`` for every unit ``d``. Degree-2
    SH span a space every rotation maps onto itself, so the least-squares fit
    over a few hundred directions is exact to rounding."""
    g = torch.Generator().manual_seed(0)
    d = torch.randn(512, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    r = torch.as_tensor(rotation, dtype=torch.float64)
    # Y(r d) m_col = Y(d) per coefficient: solve for the basis change
    return torch.linalg.lstsq(sh_basis(d @ r.T), sh_basis(d)).solution


def rotate_sh(sh: torch.Tensor, rotation) -> torch.Tensor:
    """(N, 27) channel-major coefficients for directions ``d`` -> those for
    ``rotation @ d`` (:func:`sh_rotation` applied to each colour channel)."""
    m = sh_rotation(rotation).to(sh.dtype)
    return (sh.view(-1, 3, SH_DIM) @ m.T).reshape(-1, SH_CHANNELS)
