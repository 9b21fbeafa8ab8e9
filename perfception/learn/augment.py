"""Training augmentations, seeded and switchable: one module for the 3D
tasks (segmentation and classification) and the 2D one.

3D (:func:`augment_points`, on point or voxel-centre coordinates before
quantisation, in the units of the task: metres for segmentation, voxels for
classification): dropout, a random crop, elastic distortion, rotation about
the up axis (z), a small tilt, scaling, mirroring, translation, coordinate
and feature noise, in that order. :data:`SEGMENTATION_AUGMENT` is the paper's
list with MinkowskiEngine's recipes; :data:`CLASSIFICATION_AUGMENT` the
reference's 3D classification recipe. After them the points are quantised
again (features averaged, labels by majority), so a network always sees a
proper voxel grid.

2D (:func:`augment_image`): random resized crop, flip and colour jitter;
:func:`background_augment` is PeRFception's background augmentation, a
foreground render pasted over another scene's background render.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from scipy import ndimage

from ..options import JsonConfig, fraction, nonnegative


@dataclass(frozen=True)
class AugmentConfig(JsonConfig):
    """Which 3D augmentations run, and how strongly (lengths in the task's
    units: metres for segmentation, voxels for classification).

    Attributes:
        enabled: run the augmentations at all.
        dropout: share of points dropped.
        crop: keep a random axis-aligned box covering this share of each
            horizontal extent (1 = no crop) ...
        crop_probability: ... in this share of the samples. A room's voxels
            lie mostly on its walls, at the edges of its extent, so a crop
            removes about 70 % of them; cropping every sample starves
            training (measured: held-out mIoU fell by half on generated rooms).
        elastic: (granularity, magnitude) pairs, applied in turn; the
            segmentation default is half MinkowskiEngine's ScanNet values
            ((0.2, 0.4), (0.8, 1.6)), for rooms voxelised at 5 cm and coarser.
        rotate_z: uniform rotation about z (up) in [-pi, pi].
        tilt_deg: largest tilt about x and about y (degrees).
        scale: uniform scale range, or None.
        flip: the axes mirrored, each with probability 0.5.
        translate: uniform shift on each axis.
        jitter: standard deviation of the coordinate noise.
        feature_jitter: standard deviation of Gaussian noise added to features ...
        feature_jitter_on: ... all of them, or the SH coefficients only (the
            first 27 channels of the SH modes; none otherwise).
    """

    enabled: bool = True
    dropout: float = fraction(0.1)
    crop: float = fraction(0.8)
    crop_probability: float = fraction(0.3)
    elastic: tuple = ((0.1, 0.2), (0.4, 0.8))
    rotate_z: bool = True
    tilt_deg: float = nonnegative(0.0)
    scale: tuple[float, float] | None = (0.9, 1.1)
    flip: tuple[int, ...] = (0, 1)
    translate: float = nonnegative(0.2)
    jitter: float = nonnegative(0.0)
    feature_jitter: float = nonnegative(0.01)
    feature_jitter_on: Literal["all", "sh"] = "all"


#: segmentation (metres): the paper's augmentations with MinkowskiEngine's recipes
SEGMENTATION_AUGMENT = AugmentConfig()
#: 3D classification (voxels of the kept grid): the reference's recipe
CLASSIFICATION_AUGMENT = AugmentConfig(
    dropout=0.2,
    crop=1.0,
    elastic=(),
    tilt_deg=5.0,
    flip=(0,),
    translate=2.0,
    jitter=0.3,
    feature_jitter=0.01,
    feature_jitter_on="sh",
)
NO_AUGMENT = AugmentConfig(enabled=False)


def elastic_distortion(
    points: np.ndarray, granularity: float, magnitude: float, rng: np.random.Generator
) -> np.ndarray:
    """Smooth random displacement (Simard et al.; MinkowskiEngine's version):
    Gaussian noise on a coarse grid of spacing ``granularity``, blurred twice
    by a 3-wide box in each axis, trilinearly interpolated, times
    ``magnitude`` (mean displacement about 0.12 m at the segmentation values)."""
    lo = points.min(0)
    shape = ((points.max(0) - lo) // granularity).astype(int) + 3
    noise = rng.standard_normal((3, *shape)).astype(np.float32)
    blur = np.ones(3, np.float32) / 3
    for axis in range(3):
        for _ in range(2):
            for d in range(3):
                noise[axis] = ndimage.convolve1d(noise[axis], blur, axis=d, mode="constant")
    pos = (points - lo) / granularity + 1
    disp = np.stack([ndimage.map_coordinates(noise[a], pos.T, order=1, mode="nearest") for a in range(3)], 1)
    return points + disp * magnitude


def _rotation(axis: int, angle: float) -> np.ndarray:
    m = np.eye(3)
    i, j = [k for k in range(3) if k != axis]
    m[i, i] = m[j, j] = math.cos(angle)
    m[i, j], m[j, i] = -math.sin(angle), math.sin(angle)
    return m


def augment_points(
    points: np.ndarray, feats: np.ndarray, labels: np.ndarray | None, cfg: AugmentConfig, rng: np.random.Generator
):
    """Augment (N, 3) coordinates, (N, C) features and (N,) labels (or None);
    returns new arrays (coordinates centred on their mean)."""
    if not cfg.enabled:
        return points, feats, labels
    p = points - points.mean(0)

    def keep(mask):
        nonlocal p, feats, labels
        p, feats = p[mask], feats[mask]
        labels = None if labels is None else labels[mask]

    if cfg.dropout > 0 and len(p) > 10:
        keep(rng.uniform(size=len(p)) >= cfg.dropout)
    if cfg.crop < 1.0 and len(p) > 10 and rng.uniform() < cfg.crop_probability:
        lo, hi = p.min(0), p.max(0)
        size = (hi - lo) * cfg.crop
        start = lo + rng.uniform(size=3) * (hi - lo - size)
        inside = np.all((p[:, :2] >= start[:2]) & (p[:, :2] <= start[:2] + size[:2]), axis=1)
        if inside.sum() > 0.1 * len(p):
            keep(inside)
    if cfg.elastic and len(p) > 10:
        for gran, mag in cfg.elastic:
            p = elastic_distortion(p, gran, mag, rng)
    r = np.eye(3)
    if cfg.rotate_z:
        r = _rotation(2, rng.uniform(-math.pi, math.pi))
    if cfg.tilt_deg > 0:
        for axis in (0, 1):
            r = _rotation(axis, math.radians(rng.uniform(-cfg.tilt_deg, cfg.tilt_deg))) @ r
    p = p @ r.T
    if cfg.scale is not None:
        p = p * rng.uniform(*cfg.scale)
    for axis in cfg.flip:
        if rng.uniform() < 0.5:
            p[:, axis] = -p[:, axis]
    if cfg.translate > 0:
        p = p + rng.uniform(-cfg.translate, cfg.translate, size=3)
    if cfg.jitter > 0:
        p = p + rng.normal(0, cfg.jitter, p.shape)
    if cfg.feature_jitter > 0:
        if cfg.feature_jitter_on == "all":
            feats = feats + rng.normal(0, cfg.feature_jitter, size=feats.shape).astype(feats.dtype)
        elif feats.shape[1] >= 27:
            feats = feats.copy()
            feats[:, :27] += rng.normal(0, cfg.feature_jitter, (len(feats), 27)).astype(feats.dtype)
    return p, feats, labels


# ---- 2D ---------------------------------------------------------------------


@dataclass(frozen=True)
class Augment2dConfig(JsonConfig):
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
    color_jitter: float = nonnegative(0.4)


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


def shorter_side(img: np.ndarray, size: int) -> np.ndarray:
    """The image resized (area interpolation) so its shorter side is ``size``."""
    h, w = img.shape[:2]
    s = size / min(h, w)
    if abs(s - 1) < 1e-6:
        return img
    return cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


def center_crop(img: np.ndarray, size: int) -> np.ndarray:
    """The evaluation view: shorter side to ``size``, then the centre square."""
    img = shorter_side(img, size)
    h, w = img.shape[:2]
    y0, x0 = (h - size) // 2, (w - size) // 2
    return np.ascontiguousarray(img[y0 : y0 + size, x0 : x0 + size])


def background_augment(
    foreground: np.ndarray, alpha: np.ndarray, background: np.ndarray, rng: np.random.Generator, scale_range=(0.5, 1.5)
) -> np.ndarray:
    """PeRFception's background augmentation: a foreground render (H, W, 3,
    colour in [0, 1], not premultiplied) with its alpha (H, W) pasted over
    another scene's background render (resized to H x W), the foreground
    scaled by ``U(*scale_range)`` about the image centre. Returns (H, W, 3)
    float32 in [0, 1]; ``rng`` (numpy) makes it reproducible."""
    h, w = alpha.shape
    if foreground.shape[:2] != (h, w):
        raise ValueError(f"foreground {foreground.shape[:2]} and alpha {alpha.shape} differ")
    bg = background.astype(np.float32)
    if bg.shape[:2] != (h, w):
        bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_AREA)
    s = float(rng.uniform(*scale_range))
    m = np.array([[s, 0, (1 - s) * (w - 1) / 2], [0, s, (1 - s) * (h - 1) / 2]], dtype=np.float64)
    fg = cv2.warpAffine(foreground.astype(np.float32), m, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    a = cv2.warpAffine(alpha.astype(np.float32), m, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)[..., None]
    return np.clip(fg * a + bg * (1 - a), 0, 1).astype(np.float32)


def per_sample(rng, n: int) -> list:
    """``n`` generators: one per sample of a batch when ``rng`` is a list of
    them (a distributed step's, see :mod:`.distributed`), else ``rng`` for all."""
    if isinstance(rng, np.random.Generator):
        return [rng] * n
    rngs = list(rng)
    if len(rngs) != n:
        raise ValueError(f"{len(rngs)} generators for {n} samples")
    return rngs
