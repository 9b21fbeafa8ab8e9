"""What the classifiers see: a scene's voxels (3D) or its renders and
photos (2D), their augmentations, and batches.

3D: the fitted grid's integer voxel coordinates (the object cube, turned so
the cameras' mean up is +z) with every ``stride``-th coordinate kept on each
axis (the reference keeps the even ones of its 256^3 grid: 128^3), features
``none`` (ones), ``D``, ``SH`` or ``SH+D`` (SH dequantised; the
segmentation stage's scaling). Augmentation (the reference's list): rotation
about the up axis and small tilts, scale, horizontal flip, translation,
coordinate jitter, voxel dropout, SH jitter (:data:`..augment.CLASSIFICATION_AUGMENT`);
a batch is one sparse tensor.

2D: the random-pose renders of the builder (``poses/random_XXXX.png`` with
its ``_fg`` RGBA and ``_bg`` layers) or any image; PeRFception's background
augmentation with probability ``p`` (this view's foreground over another
training scene's background), then random resized crop, horizontal flip and
colour jitter (:mod:`..augment`), normalised with the ImageNet mean and deviation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ...errors import InputError
from ..augment import AugmentConfig, augment_points, background_augment, per_sample, shorter_side
from ..models.resnet2d import IMAGENET_MEAN, IMAGENET_STD
from ..segmentation.data import FEATURE_MODES, VoxelScene
from ..sparse import SparseTensor, voxelize

FEATURES_3D = ("none", "D", "SH", "SH+D")


def object_voxels(scene_file: Path, stride: int = 1, min_density: float = 0.0, name: str | None = None) -> VoxelScene:
    """A fitted scene's voxels for 3D classification (see the module
    docstring): ``centers`` are grid coordinates divided by ``stride``."""
    from ...radiance.formats.scene_file import load_scene

    g = load_scene(scene_file).grid
    coords = g.coords.numpy()
    keep = np.all(coords % stride == 0, axis=1)
    if min_density > 0:
        keep &= g.density.numpy() >= min_density
    if not keep.any():
        raise InputError(
            scene_file, "the scene has no voxels to classify", "refit it, or lower ${min_density} / ${stride}"
        )
    return VoxelScene(
        name or Path(scene_file).parent.name,
        (coords[keep] // stride).astype(np.float64),
        1.0,
        None,
        g.density.numpy()[keep].astype(np.float32),
        g.sh.numpy()[keep].astype(np.float32),
        None,
        Path(scene_file),
    )


def voxel_batch(
    scenes: Sequence[VoxelScene],
    features: str,
    augment: AugmentConfig,
    rng,
    device="cpu",
    dtype: torch.dtype = torch.float32,
) -> SparseTensor:
    """The scenes, augmented (:func:`..augment.augment_points`, in voxels) and
    quantised, as one sparse tensor (batch index = position); ``rng`` a
    generator, or one per scene (:func:`..augment.per_sample`)."""
    coords, feats = voxel_arrays(scenes, features, augment, rng)
    return SparseTensor.from_coords(coords.to(device), feats.to(device, dtype))


def voxel_arrays(
    scenes: Sequence[VoxelScene], features: str, augment: AugmentConfig, rng
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`voxel_batch`'s (N, 4) integer coordinates (batch index first)
    and (N, C) float32 features, on the CPU (what a DataLoader worker hands back)."""
    pts, feats, batch = [], [], []
    for b, (s, g) in enumerate(zip(scenes, per_sample(rng, len(scenes)), strict=True)):
        p, f, _ = augment_points(s.centers, s.features(features), None, augment, g)
        pts.append(p - p.min(0))  # non-negative voxel coordinates, as the segmentation batches have
        feats.append(f)
        batch.append(np.full(len(p), b, np.int64))
    v = voxelize(
        torch.from_numpy(np.concatenate(pts) + 0.5),
        1.0,
        torch.from_numpy(np.concatenate(feats).astype(np.float32)),
        None,
        torch.from_numpy(np.concatenate(batch)),
    )
    return v.coords, v.feats


def in_channels(features: str) -> int:
    return FEATURE_MODES[features]


# ---- 2D ---------------------------------------------------------------------


@dataclass(frozen=True)
class ImageView:
    """One image of a scene: the render (or photo) and, for renders, the
    foreground (RGBA, colour not premultiplied) and background layers.
    Arrays are float32 in [0, 1], (H, W, 3) / (H, W)."""

    rgb: np.ndarray
    fg: np.ndarray | None = None
    alpha: np.ndarray | None = None
    bg: np.ndarray | None = None


def read_rgb(path: Path, size: int | None = None) -> np.ndarray:
    """An image file as (H, W, 3) float32 RGB in [0, 1], optionally resized so its shorter side is ``size``."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot be read as an image", "check the file")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    out = (img.astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 255.0)).astype(np.float32)
    return shorter_side(out, size) if size else out


def render_views(poses: Path | None, scene_file: Path) -> list[ImageView]:
    """The random-pose renders of a scene (its ``poses/`` folder)."""
    if poses is None or not poses.is_dir():
        raise InputError(
            scene_file.parent,
            "the scene has no random-pose renders (poses/random_*.png)",
            "build the dataset with ${random_poses} N (object kinds), or render them with apps/render.py (random "
            "poses)",
        )
    views = []
    for rgb in sorted(poses.glob("random_[0-9][0-9][0-9][0-9].png")):
        fg_path, bg_path = rgb.with_name(rgb.stem + "_fg.png"), rgb.with_name(rgb.stem + "_bg.png")
        fg = alpha = bg = None
        if fg_path.is_file() and bg_path.is_file():
            rgba = cv2.imread(str(fg_path), cv2.IMREAD_UNCHANGED)
            fg = cv2.cvtColor(rgba[..., :3], cv2.COLOR_BGR2RGB).astype(np.float32) / 255
            alpha = rgba[..., 3].astype(np.float32) / 255
            bg = read_rgb(bg_path)
        views.append(ImageView(read_rgb(rgb), fg, alpha, bg))
    if not views:
        raise InputError(poses, "holds no random_XXXX.png render", "render the scene's random poses again")
    return views


def background_swap(view: ImageView, other: ImageView, rng: np.random.Generator) -> np.ndarray:
    """This view's foreground over ``other``'s background (PeRFception's
    background augmentation); the render itself when a layer is missing."""
    if view.fg is None or other.bg is None:
        return view.rgb
    return background_augment(view.fg, view.alpha, other.bg, rng)


def to_tensor(images: Sequence[np.ndarray], device="cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, 3, S, S) normalised float tensor from (S, S, 3) images in [0, 1]."""
    x = torch.from_numpy(np.stack(images).astype(np.float32)).permute(0, 3, 1, 2)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((x - mean) / std).to(device, dtype)
