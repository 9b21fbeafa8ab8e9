"""Rendering: rays in world and grid space, the forward render on either
backend (the fused kernel or PyTorch), the PyTorch and float64 reference
renderers, the background model and what a ray's foreground leaves it."""

from __future__ import annotations

from ...exports import lazy_exports

#: public name -> the module of this package that defines it
_WHERE = {
    "RayBatch": "rays",
    "GridRays": "rays",
    "camera_rays": "rays",
    "to_grid_space": "rays",
    "render": "backend",
    "Backend": "backend",
    "RenderOutput": "torch_renderer",
    "render_rays": "torch_renderer",
    "render_chunked": "torch_renderer",
    "render_rays_reference": "reference",
    "Background": "background",
    "render_background": "background",
    "background_transmittance": "transmittance",
    "beta_loss": "transmittance",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _WHERE)
