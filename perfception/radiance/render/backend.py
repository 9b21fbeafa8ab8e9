"""The backend seam: which implementation every fused op of radiance runs.

``"kernel"`` is the fused C++/OpenMP CPU kernel (:mod:`.._kernel`, every
compiled call), ``"torch"`` the PyTorch path (:mod:`.._torch_impl`, CPU or
CUDA); ``"auto"`` takes the kernel for CPU tensors when it builds, else
PyTorch. Both give the same colours and gradients (to float rounding and
the 1e-7 early-termination threshold).

A run resolves its backend once (:meth:`Backend.of`) and passes the
:class:`Backend` down; every op also takes the name and resolves it for
its tensors' device.
"""

from __future__ import annotations

import torch

from ... import extension
from .._kernel import KERNEL
from ..grid.plenoxel_grid import PlenoxelGrid
from .rays import GridRays
from .torch_renderer import RenderOutput


class Backend(extension.Backend):
    """radiance's resolved backend: its ops are :mod:`.._kernel`'s or :mod:`.._torch_impl`'s."""

    IMPLEMENTATIONS = {"kernel": "perfception.radiance._kernel", "torch": "perfception.radiance._torch_impl"}

    @classmethod
    def of(cls, backend: str, device="cpu") -> Backend:
        """``backend`` resolved for tensors on ``device`` (a resolved one as it is)."""
        return cls.resolve(KERNEL, backend, torch.device(device))


def render(
    grid: PlenoxelGrid, rays: GridRays, background: torch.Tensor, backend: str = "auto", chunk: int = 16384
) -> RenderOutput:
    """Forward rendering of grid-space rays (no gradients)."""
    return Backend.of(backend, grid.device).ops.render(grid, rays, background, chunk)
