"""Training augmentations (the paper's list, MinkowskiEngine's recipes),
seeded and switchable, on voxel centres in metres before quantisation.

Geometric: random rotation about the up axis (z), scaling, horizontal flip,
translation, elastic distortion, coordinate dropout, random crop. Feature:
Gaussian jitter. After them the points are quantised again at the scene's
voxel size (features averaged, labels by majority), so the network always
sees a proper voxel grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ...options import check_fields


@dataclass(frozen=True)
class AugmentConfig:
    """Which augmentations run, and how strongly.

    Attributes:
        enabled: run the augmentations at all.
        rotate_z: uniform rotation about z in [-pi, pi].
        scale: uniform scale range.
        flip: mirror x and/or y with probability 0.5 each.
        translate: uniform shift in metres (each of x, y, z).
        elastic: (granularity, magnitude) pairs in metres, applied in turn;
            the default is half MinkowskiEngine's ScanNet values
            ((0.2, 0.4), (0.8, 1.6)), for rooms voxelised at 5 cm and coarser.
        dropout: share of points dropped.
        crop: keep a random axis-aligned box covering this share of each
            horizontal extent (1 = no crop) ...
        crop_probability: ... in this share of the samples. A room's voxels
            lie mostly on its walls, at the edges of its extent, so a crop
            removes about 70 % of them; cropping every sample starves
            training (measured: held-out mIoU fell by half on generated rooms).
        jitter: standard deviation of Gaussian noise added to features.
    """

    enabled: bool = True
    rotate_z: bool = True
    scale: tuple[float, float] | None = (0.9, 1.1)
    flip: bool = True
    translate: float = 0.2
    elastic: tuple = ((0.1, 0.2), (0.4, 0.8))
    dropout: float = 0.1
    crop: float = 0.8
    crop_probability: float = 0.3
    jitter: float = 0.01

    def __post_init__(self):
        check_fields(self, nonnegative=("translate", "jitter"), fraction=("dropout", "crop", "crop_probability"))


NO_AUGMENT = AugmentConfig(enabled=False)


def elastic_distortion(
    points: np.ndarray, granularity: float, magnitude: float, rng: np.random.Generator
) -> np.ndarray:
    """Smooth random displacement (Simard et al.; MinkowskiEngine's version):
    Gaussian noise on a coarse grid of spacing ``granularity`` metres, blurred
    twice by a 3-wide box in each axis, trilinearly interpolated, times
    ``magnitude`` (mean displacement about 0.12 m at the default values)."""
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


def augment_points(
    points: np.ndarray, feats: np.ndarray, labels: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
):
    """Augment (N, 3) metres, (N, C) features and (N,) labels; returns new arrays."""
    if not cfg.enabled:
        return points, feats, labels
    p = points - points.mean(0)
    if cfg.dropout > 0 and len(p) > 10:
        keep = rng.uniform(size=len(p)) >= cfg.dropout
        p, feats, labels = p[keep], feats[keep], labels[keep]
    if cfg.crop < 1.0 and len(p) > 10 and rng.uniform() < cfg.crop_probability:
        lo, hi = p.min(0), p.max(0)
        size = (hi - lo) * cfg.crop
        start = lo + rng.uniform(size=3) * (hi - lo - size)
        keep = np.all((p[:, :2] >= start[:2]) & (p[:, :2] <= start[:2] + size[:2]), axis=1)
        if keep.sum() > 0.1 * len(p):
            p, feats, labels = p[keep], feats[keep], labels[keep]
    if cfg.elastic and len(p) > 10:
        for gran, mag in cfg.elastic:
            p = elastic_distortion(p, gran, mag, rng)
    if cfg.rotate_z:
        a = rng.uniform(-math.pi, math.pi)
        c, s = math.cos(a), math.sin(a)
        p = p @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    if cfg.scale is not None:
        p = p * rng.uniform(*cfg.scale)
    if cfg.flip:
        for axis in (0, 1):
            if rng.uniform() < 0.5:
                p[:, axis] = -p[:, axis]
    if cfg.translate > 0:
        p = p + rng.uniform(-cfg.translate, cfg.translate, size=3)
    if cfg.jitter > 0:
        feats = feats + rng.normal(0, cfg.jitter, size=feats.shape).astype(feats.dtype)
    return p, feats, labels
