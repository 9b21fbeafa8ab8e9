"""svox2 itself (``../shared/reference/svox2-ee80e2c``, BSD-2), imported as
the oracle of the conversions: its pure-PyTorch CPU renderer at its own
cameras (OpenCV axes, pixel centres at +0.5, half-voxel steps)."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest
import torch

from tests.data_paths import SVOX2_REFERENCE


def import_svox2():
    if not (SVOX2_REFERENCE / "svox2" / "__init__.py").is_file():
        pytest.skip(f"svox2's reference package is not at {SVOX2_REFERENCE} (set PERFCEPTION_SVOX2)")
    if str(SVOX2_REFERENCE) not in sys.path:
        sys.path.insert(0, str(SVOX2_REFERENCE))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "CUDA extension svox2.csrc could not be loaded"
        import svox2
    return svox2


def svox2_render(grid, c2w: np.ndarray, f: float, w: int, h: int, brightness: float) -> np.ndarray:
    """(h, w, 3) float image of a svox2 grid at an OpenCV camera-to-world
    pose in svox2's world (principal point at the image centre)."""
    svox2 = import_svox2()
    grid.opt.background_brightness = brightness
    cam = svox2.Camera(torch.tensor(c2w, dtype=torch.float32), f, f, w / 2, h / 2, w, h)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rays = cam.gen_rays()
        n = len(rays.origins)
        out = torch.cat([grid.volume_render(rays[i : i + 4096], use_kernel=False) for i in range(0, n, 4096)])
    return out.clamp(0, 1).reshape(h, w, 3).numpy()
