"""Rendering whole cameras, and image-quality metrics on held-out views.

PSNR and SSIM (scikit-image, on [0, 1] RGB) per view and averaged, and the
share of views above 15/20/25 dB. LPIPS needs network weights that cannot be
downloaded here: it is reported only when the user points to local weights
(see :mod:`.lpips`); otherwise ``lpips_mean`` is null with the reason.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from skimage.metrics import structural_similarity

from ...geometry.camera import Camera
from ...io import to_uint8, write_image
from ..config import background_value
from ..grid.plenoxel_grid import PlenoxelGrid
from ..render.backend import render
from ..render.background import Background, grid_rays_to_unit, render_background
from ..render.rays import camera_rays, to_grid_space
from ..render.transmittance import background_transmittance


@dataclass(frozen=True)
class RenderedImage:
    """``rgb`` (H, W, 3) float32 in [0, 1], ``alpha`` (H, W) opacity of the
    grid (1 - transmittance), ``depth`` (H, W) expected depth along the
    camera's z axis in world units (0 where the ray sees nothing). With a
    background model also its layers: ``foreground`` (H, W, 3), the grid's
    colour alone (premultiplied by ``alpha``), and ``background`` (H, W, 3),
    the background model's colour alone; ``rgb = foreground + (1 - alpha) * background``
    (a ray stopped by the grid leaves nothing for the background)."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    foreground: np.ndarray | None = None
    background: np.ndarray | None = None


def background_colors(bg: Background, rays, resolution: int, backend: str = "auto", chunk: int = 16384) -> torch.Tensor:
    """The background model's colour (B, 3) of grid-space rays, in chunks (no gradients)."""
    if rays.step_scale is not None:
        raise ValueError("a background model over a box grid (a per-axis radius) is not supported")
    out = []
    with torch.no_grad():
        for s in range(0, len(rays.origins), chunk):
            o, d = rays.origins[s : s + chunk], rays.dirs[s : s + chunk]
            out.append(render_background(bg, grid_rays_to_unit(o, resolution), d, backend=backend).rgb)
    return torch.cat(out) if out else torch.zeros(0, 3)


def render_camera(
    grid: PlenoxelGrid,
    camera: Camera,
    background: str | Background = "black",
    backend: str = "auto",
    near_clip: float = 0.0,
) -> RenderedImage:
    """Render one camera (OpenCV camera-to-world, world frame of the data;
    distorted cameras render distorted) over a named constant background or
    a background model (then with its layers, see :class:`RenderedImage`)."""
    rays = camera_rays(camera, grid.device)
    g = to_grid_space(rays, grid.world_to_grid, grid.resolution, near_clip)
    h, w = camera.height, camera.width
    fg_img = bg_img = None
    if isinstance(background, Background):
        out = render(grid, g, torch.zeros(len(rays), 3, device=grid.device), backend)
        bg_rgb = background_colors(background, g, grid.resolution, backend).to(out.rgb.dtype)
        left = background_transmittance(out.log_transmittance)
        composite = out.rgb + left[:, None] * bg_rgb
        fg_img = out.rgb.clamp(0, 1).cpu().numpy().reshape(h, w, 3).astype(np.float32)
        bg_img = bg_rgb.clamp(0, 1).cpu().numpy().reshape(h, w, 3).astype(np.float32)
    else:
        bg = torch.full((len(rays), 3), background_value(background, random_as=0.5), device=grid.device)
        out = render(grid, g, bg, backend)
        composite = out.rgb
    rgb = composite.clamp(0, 1).cpu().numpy().reshape(h, w, 3).astype(np.float32)
    alpha = (1 - out.transmittance).cpu().numpy().reshape(h, w)
    # t is in voxels along the unit ray: world length = t * voxel size; z = length * cos.
    voxel_m = grid.normalization.voxel_size(grid.resolution)
    if g.step_scale is not None:  # a box: a voxel step is a different length on each ray
        voxel_m = voxel_m * g.step_scale.cpu().numpy()
    dirs = rays.dirs.cpu().numpy()
    cos = dirs @ camera.forward
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.where(
            alpha.ravel() > 1e-3, out.depth_t.cpu().numpy() / np.maximum(alpha.ravel(), 1e-6) * voxel_m * cos, 0.0
        )
    return RenderedImage(rgb, alpha, depth.reshape(h, w).astype(np.float32), fg_img, bg_img)


def mse(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean squared error of a render (clipped to [0, 1]) against its target."""
    return float(np.mean((np.clip(pred, 0, 1) - gt) ** 2))


#: the PSNR of an exact match (dB): an MSE of 1e-10, so the figure is a number JSON can hold
PSNR_EXACT = 100.0


def psnr(pred: np.ndarray, gt: np.ndarray) -> float:
    """PSNR (dB) of a render against its target, both in [0, 1]; at most
    :data:`PSNR_EXACT`."""
    return float(-10.0 * np.log10(max(mse(pred, gt), 10 ** (-PSNR_EXACT / 10))))


def ssim(pred: np.ndarray, gt: np.ndarray) -> float:
    return float(structural_similarity(np.clip(pred, 0, 1), gt, channel_axis=2, data_range=1.0))


def error_strip(pred: np.ndarray, gt: np.ndarray, max_error: float = 0.25) -> np.ndarray:
    """uint8 RGB strip: render | ground truth | error map (|difference|, JET, 0-``max_error``)."""
    err = np.abs(np.clip(pred, 0, 1) - gt).mean(2)
    heat = cv2.applyColorMap(np.clip(err / max_error * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    return np.concatenate([to_uint8(pred), to_uint8(gt), heat], axis=1)


#: the LPIPS figures a view can carry (VGG, the paper's; AlexNet)
LPIPS_KEYS = ("lpips", "lpips_alex")


def evaluate_views(
    grid: PlenoxelGrid,
    cameras: Sequence[Camera],
    targets: Sequence[np.ndarray],
    names: Sequence[str],
    *,
    background: str | Background = "black",
    backend: str = "auto",
    strips_dir: Path | None = None,
    lpips_fn=None,
    masks: Sequence[np.ndarray] | None = None,
    near_clip: float = 0.0,
) -> dict:
    """Render each camera, compare with its target (H, W, 3) float in [0, 1].

    Returns ``psnr_mean``, ``ssim_mean``, ``lpips_mean`` (LPIPS-VGG) and
    ``lpips_alex_mean`` (or None: no ``lpips_fn``, see
    :class:`~perfception.radiance.evaluate.lpips.LpipsMetrics`, or views too small),
    ``per_view`` (name, psnr, ssim[, lpips, lpips_alex]) and
    ``share_above_{15,20,25}_db``.
    With foreground ``masks`` (H, W) bool also, per view and averaged, the
    PSNR inside the mask (``psnr_fg``) and the IoU of the mask with the
    rendered foreground (grid alpha above 0.1, ``mask_iou``).
    """
    per_view = []
    for k, (cam, gt, name) in enumerate(zip(cameras, targets, names)):
        img = render_camera(grid, cam, background, backend, near_clip)
        row = {"name": str(name), "psnr": psnr(img.rgb, gt), "ssim": ssim(img.rgb, gt)}
        if masks is not None:
            m = np.asarray(masks[k], bool)
            row["psnr_fg"] = psnr(img.rgb[m], gt[m]) if m.any() else None
            pred = img.alpha > 0.1
            union = np.logical_or(pred, m).sum()
            row["mask_iou"] = float(np.logical_and(pred, m).sum() / union) if union else None
        if lpips_fn is not None:
            row.update(lpips_fn(img.rgb, gt))
        per_view.append(row)
        if strips_dir is not None:
            safe = str(name).replace("/", "_")
            write_image(Path(strips_dir) / f"test_{safe}.png", error_strip(img.rgb, gt))
    p = np.array([v["psnr"] for v in per_view]) if per_view else np.zeros(0)
    out = {
        "psnr_mean": float(p.mean()) if len(p) else None,
        "ssim_mean": float(np.mean([v["ssim"] for v in per_view])) if per_view else None,
        "per_view": per_view,
    }
    for key in LPIPS_KEYS:
        vals = [v[key] for v in per_view if key in v]
        out[f"{key}_mean"] = float(np.mean(vals)) if vals else None
    for db in (15, 20, 25):
        out[f"share_above_{db}_db"] = float((p > db).mean()) if len(p) else None
    if masks is not None:
        for key in ("psnr_fg", "mask_iou"):
            vals = [v[key] for v in per_view if v.get(key) is not None]
            out[f"{key}_mean"] = float(np.mean(vals)) if vals else None
    return out
