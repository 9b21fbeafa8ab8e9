"""The fused C++/OpenMP CPU Plenoxel kernel (``csrc/plenoxel_cpu.cpp``), built
on first use; see :mod:`perfception.extension` for the build and fallback."""

from __future__ import annotations

from pathlib import Path

from ..extension import CppKernel

CSRC = Path(__file__).with_name("csrc")
SOURCE = CSRC / "plenoxel_cpu.cpp"
_KERNEL = CppKernel(
    "perfception_plenoxel_cpu",
    SOURCE,
    "fused CPU Plenoxel kernel",
    headers=tuple(sorted((CSRC / "plenoxel").glob("*.h"))),
)


def load_kernel(verbose: bool = False):
    """The compiled module, or None (with one warning) if it cannot be built.

    Set ``PERFCEPTION_NO_KERNEL=1`` to never try (the PyTorch path is used).
    """
    return _KERNEL.load(verbose)


def kernel_for(backend: str, device="cpu"):
    """The module under ``backend`` for tensors on ``device``, or None for the
    PyTorch path (:meth:`perfception.extension.CppKernel.for_backend`: the
    one rule every fused op of the fitter and renderers follows)."""
    return _KERNEL.for_backend(backend, device)
