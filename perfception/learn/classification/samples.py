"""What the classifiers see: a scene's voxels (3D) or its renders and
photos (2D), their augmentations, and batches.

3D: the fitted grid's integer voxel coordinates (the object cube, turned so
the cameras' mean up is +z) with every ``stride``-th coordinate kept on each
axis (the reference keeps the even ones of its 256^3 grid: 128^3), features
``none`` (ones), ``D``, ``SH`` or ``SH+D`` (SH dequantised; the
segmentation stage's scaling). Augmentation (the reference's list): rotation
about the up axis and small tilts, scale, horizontal flip, translation,
coordinate jitter, voxel dropout, SH jitter; a batch is one sparse tensor.

2D: the random-pose renders of the builder (``poses/random_XXXX.png`` with
its ``_fg`` RGBA and ``_bg`` layers) or any image; PeRFception's background
augmentation with probability ``p`` (this view's foreground over another
training scene's background), then random resized crop, horizontal flip and
colour jitter, normalised with the ImageNet mean and deviation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ...errors import InputError
from ...options import check_fields
from ..models.resnet2d import IMAGENET_MEAN, IMAGENET_STD
from ..segmentation.data import FEATURE_MODES, VoxelScene
from ..sparse import SparseTensor, voxelize

FEATURES_3D = ("none", "D", "SH", "SH+D")


def object_voxels(scene_file: Path, stride: int = 1, min_density: float = 0.0, name: str | None = None) -> VoxelScene:
    """A fitted scene's voxels for 3D classification (see the module
    docstring): ``centers`` are grid coordinates divided by ``stride``."""
    from ...radiance.scene_file import load_scene

    g = load_scene(scene_file).grid
    coords = g.coords.numpy()
    keep = np.all(coords % stride == 0, axis=1)
    if min_density > 0:
        keep &= g.density.numpy() >= min_density
    if not keep.any():
        raise InputError(
            scene_file, "the scene has no voxels to classify", "refit it, or lower --min-density / --stride"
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


@dataclass(frozen=True)
class Augment3dConfig:
    """The 3D training augmentations (units: voxels of the kept grid).

    Attributes:
        enabled: run them at all.
        rotate_up: uniform rotation about the up axis (z).
        tilt_deg: largest tilt about x and y (degrees).
        scale: uniform scale range.
        flip: mirror x with probability 0.5.
        translate: uniform shift on each axis (voxels).
        jitter: standard deviation of the coordinate noise (voxels).
        dropout: share of voxels dropped.
        sh_jitter: standard deviation of the noise on SH features.
    """

    enabled: bool = True
    rotate_up: bool = True
    tilt_deg: float = 5.0
    scale: tuple[float, float] = (0.9, 1.1)
    flip: bool = True
    translate: float = 2.0
    jitter: float = 0.3
    dropout: float = 0.2
    sh_jitter: float = 0.01

    def __post_init__(self):
        check_fields(self, nonnegative=("tilt_deg", "translate", "jitter", "sh_jitter"), fraction=("dropout",))


def augment_voxels(p: np.ndarray, f: np.ndarray, features: str, cfg: Augment3dConfig, rng: np.random.Generator):
    """Augmented (N, 3) coordinates and (N, C) features (new arrays)."""
    if not cfg.enabled:
        return p, f
    if cfg.dropout > 0 and len(p) > 20:
        keep = rng.uniform(size=len(p)) >= cfg.dropout
        p, f = p[keep], f[keep]
    c = p.mean(0)
    p = p - c
    r = np.eye(3)
    if cfg.rotate_up:
        a = rng.uniform(-math.pi, math.pi)
        r = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]]) @ r
    if cfg.tilt_deg > 0:
        for axis in (0, 1):
            t = math.radians(rng.uniform(-cfg.tilt_deg, cfg.tilt_deg))
            m = np.eye(3)
            i, j = [k for k in range(3) if k != axis]
            m[i, i] = m[j, j] = math.cos(t)
            m[i, j], m[j, i] = -math.sin(t), math.sin(t)
            r = m @ r
    p = p @ r.T * rng.uniform(*cfg.scale)
    if cfg.flip and rng.uniform() < 0.5:
        p[:, 0] = -p[:, 0]
    p = p + c + rng.uniform(-cfg.translate, cfg.translate, 3)
    if cfg.jitter > 0:
        p = p + rng.normal(0, cfg.jitter, p.shape)
    if cfg.sh_jitter > 0 and features in ("SH", "SH+D"):
        f = f.copy()
        f[:, :27] += rng.normal(0, cfg.sh_jitter, (len(f), 27)).astype(np.float32)
    return p, f


def voxel_batch(
    scenes: Sequence[VoxelScene], features: str, augment: Augment3dConfig, rng: np.random.Generator, device="cpu"
) -> SparseTensor:
    """The scenes, augmented and quantised, as one sparse tensor (batch index = position)."""
    pts, feats, batch = [], [], []
    for b, s in enumerate(scenes):
        p, f = augment_voxels(s.centers, s.features(features), features, augment, rng)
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
    return SparseTensor.from_coords(v.coords.to(device), v.feats.to(device))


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
    return _shorter_side(out, size) if size else out


def _shorter_side(img: np.ndarray, size: int) -> np.ndarray:
    h, w = img.shape[:2]
    s = size / min(h, w)
    if abs(s - 1) < 1e-6:
        return img
    return cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def render_views(poses: Path | None, scene_file: Path) -> list[ImageView]:
    """The random-pose renders of a scene (its ``poses/`` folder)."""
    if poses is None or not poses.is_dir():
        raise InputError(
            scene_file.parent,
            "the scene has no random-pose renders (poses/random_*.png)",
            "build the dataset with --random-poses N (object kinds), or render them with apps/render.py --random-poses",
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


@dataclass(frozen=True)
class Augment2dConfig:
    """The 2D training augmentations.

    Attributes:
        enabled: run them at all (background augmentation is separate).
        crop_scale: area range of the random resized crop.
        crop_ratio: aspect-ratio range of the crop.
        flip: horizontal flip with probability 0.5.
        color_jitter: brightness, contrast and saturation jitter strength.
    """

    enabled: bool = True
    crop_scale: tuple[float, float] = (0.35, 1.0)
    crop_ratio: tuple[float, float] = (0.75, 1.3333)
    flip: bool = True
    color_jitter: float = 0.4

    def __post_init__(self):
        check_fields(self, nonnegative=("color_jitter",))


def background_swap(view: ImageView, other: ImageView, rng: np.random.Generator) -> np.ndarray:
    """This view's foreground over ``other``'s background (PeRFception's
    background augmentation); the render itself when a layer is missing."""
    from ...radiance.render_job import background_augment

    if view.fg is None or other.bg is None:
        return view.rgb
    return background_augment(view.fg, view.alpha, other.bg, rng)


def augment_image(img: np.ndarray, size: int, cfg: Augment2dConfig, rng: np.random.Generator) -> np.ndarray:
    """Random resized crop to ``size`` x ``size``, flip, colour jitter (H, W, 3 in [0, 1])."""
    h, w = img.shape[:2]
    if not cfg.enabled:
        return center_crop(img, size)
    for _ in range(10):
        area = h * w * rng.uniform(*cfg.crop_scale)
        ratio = math.exp(rng.uniform(math.log(cfg.crop_ratio[0]), math.log(cfg.crop_ratio[1])))
        cw, ch = int(round(math.sqrt(area * ratio))), int(round(math.sqrt(area / ratio)))
        if 0 < cw <= w and 0 < ch <= h:
            x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
            break
    else:
        cw = ch = min(h, w)
        x0, y0 = (w - cw) // 2, (h - ch) // 2
    out = cv2.resize(img[y0 : y0 + ch, x0 : x0 + cw], (size, size), interpolation=cv2.INTER_LINEAR)
    if cfg.flip and rng.uniform() < 0.5:
        out = out[:, ::-1]
    j = cfg.color_jitter
    if j > 0:
        out = out * rng.uniform(1 - j, 1 + j)  # brightness
        mean = out.mean()
        out = (out - mean) * rng.uniform(1 - j, 1 + j) + mean  # contrast
        grey = out.mean(2, keepdims=True)
        out = (out - grey) * rng.uniform(1 - j, 1 + j) + grey  # saturation
    return np.clip(out, 0, 1).astype(np.float32)


def center_crop(img: np.ndarray, size: int) -> np.ndarray:
    """The evaluation view: shorter side to ``size``, then the centre square."""
    img = _shorter_side(img, size)
    h, w = img.shape[:2]
    y0, x0 = (h - size) // 2, (w - size) // 2
    return np.ascontiguousarray(img[y0 : y0 + size, x0 : x0 + size])


def to_tensor(images: Sequence[np.ndarray], device="cpu") -> torch.Tensor:
    """(B, 3, S, S) normalised float tensor from (S, S, 3) images in [0, 1]."""
    x = torch.from_numpy(np.stack(images).astype(np.float32)).permute(0, 3, 1, 2)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return ((x - mean) / std).to(device)
