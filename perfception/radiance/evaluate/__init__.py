"""Scoring and rendering fitted scenes: PSNR, SSIM and LPIPS on held-out
views, error strips, and the renders of a stored scene at any cameras."""

from __future__ import annotations

from ...exports import lazy_exports

#: public name -> the module of this package that defines it
_WHERE = {
    "RenderedImage": "metrics",
    "render_camera": "metrics",
    "psnr": "metrics",
    "ssim": "metrics",
    "evaluate_views": "metrics",
    "error_strip": "metrics",
    "load_lpips": "lpips",
    "default_lpips": "lpips",
    "RenderConfig": "render_job",
    "render_cameras": "render_job",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _WHERE)
