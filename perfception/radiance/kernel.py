"""The fused C++/OpenMP CPU kernel: built with ``torch.utils.cpp_extension``
on first use (cached by torch under ``~/.cache/torch_extensions``), with a
clear fallback to the PyTorch path when it cannot be built."""

from __future__ import annotations

import os
import threading
import warnings
from pathlib import Path
from typing import Optional

SOURCE = Path(__file__).with_name("csrc") / "plenoxel_cpu.cpp"
_lock = threading.Lock()
_module = None
_failed: Optional[str] = None


def load_kernel(verbose: bool = False):
    """The compiled module, or None (with one warning) if it cannot be built.

    Set ``PERFCEPTION_NO_KERNEL=1`` to never try (the PyTorch path is used).
    """
    global _module, _failed
    if _module is not None or _failed is not None:
        return _module
    with _lock:
        if _module is not None or _failed is not None:
            return _module
        if os.environ.get("PERFCEPTION_NO_KERNEL"):
            _failed = "disabled by PERFCEPTION_NO_KERNEL"
            return None
        try:
            from torch.utils.cpp_extension import load

            flags = ["-O3", "-fopenmp", "-march=native", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math"]
            _module = load(
                name="perfception_plenoxel_cpu",
                sources=[str(SOURCE)],
                extra_cflags=flags,
                extra_ldflags=["-fopenmp"],
                verbose=verbose,
            )
        except Exception as e:  # a missing compiler, headers or ninja
            _failed = f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
            warnings.warn(
                f"the fused CPU Plenoxel kernel could not be built ({_failed}); using the slower PyTorch path. "
                "Install a C++ compiler (g++) and ninja to enable it.",
                RuntimeWarning,
                stacklevel=2,
            )
    return _module


def kernel_status() -> str:
    """'ready', 'not built yet' or why it is unavailable."""
    if _module is not None:
        return "ready"
    return _failed or "not built yet"
