"""Training and test views: a compact uint8 image cache and a ray sampler.

Frames are read once, resized, and kept as uint8 (F, H, W, 3) with their
alpha (if any); each step draws random (frame, pixel) pairs and builds those
rays on the fly from the frame's camera, so no float ray is stored: a
1,500-frame 640x480 scan costs 1.4 GB of uint8 instead of ~16 GB of rays.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ...errors import InputError
from ...geometry.camera import Camera
from ...geometry.scene import Scene
from ...progress import Progress
from ..render.rays import RayBatch


@dataclass
class ViewSet:
    """Posed images at one resolution.

    Attributes:
        cameras: one :class:`Camera` per view (OpenCV, camera-to-world).
        images: (F, H, W, 3) uint8 RGB.
        alpha: (F, H, W) uint8 coverage, or None (opaque images).
        names: the source frame names.
        masks: (F, H, W) bool foreground masks (CO3D's), or None when no frame has one.
        frames: each view's index in the scene it was read from (capture
            order for a sequence), or None.
    """

    cameras: list
    images: torch.Tensor
    alpha: torch.Tensor | None
    names: list
    masks: np.ndarray | None = None
    frames: list | None = None

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def size(self) -> tuple[int, int]:
        return int(self.images.shape[2]), int(self.images.shape[1])

    @staticmethod
    def from_scene(
        scene: Scene,
        indices: Sequence[int],
        image_size: tuple | None = None,
        show_progress: bool = False,
        desc: str = "views",
    ) -> ViewSet:
        """Read ``scene[i]`` for the indices, resized to ``image_size`` (W, H)."""
        cams, imgs, alphas, names, masks = [], [], [], [], []
        bar = Progress(len(indices), f"reading {desc}", enabled=show_progress)
        for _, frame in scene.iter_frames(indices):
            if isinstance(frame, Exception):
                raise frame
            if image_size is not None:
                frame = frame.resized(*image_size)
            if imgs and frame.color.shape != imgs[0].shape:
                raise InputError(
                    frame.files.color,
                    f"frame size {frame.size} differs from the first frame's",
                    "set ${image_size} so all frames are resized to one size",
                )
            cams.append(frame.camera)
            imgs.append(frame.color)
            alphas.append(None if frame.alpha is None else np.round(frame.alpha * 255).astype(np.uint8))
            names.append(frame.name)
            masks.append(frame.mask)
            bar.update()
        bar.close()
        alpha = None
        if any(a is not None for a in alphas):
            alpha = torch.from_numpy(
                np.stack([a if a is not None else np.full(imgs[0].shape[:2], 255, np.uint8) for a in alphas])
            )
        mask = None
        if any(m is not None for m in masks):
            mask = np.stack([m.astype(bool) if m is not None else np.ones(imgs[0].shape[:2], bool) for m in masks])
        return ViewSet(cams, torch.from_numpy(np.stack(imgs)), alpha, names, mask, [int(i) for i in indices])

    def target(self, i: int, background: np.ndarray) -> np.ndarray:
        """View i as float32 (H, W, 3) in [0, 1], composited over ``background`` (3,)."""
        rgb = self.images[i].numpy().astype(np.float32) / 255.0
        if self.alpha is None:
            return rgb
        a = self.alpha[i].numpy().astype(np.float32)[..., None] / 255.0
        return rgb * a + np.asarray(background, np.float32) * (1 - a)


class RaySampler:
    """Random training rays from a :class:`ViewSet`, built per batch.

    Camera-space pixel directions are computed in closed form for ideal
    pinholes and looked up in a per-intrinsics table for distorted cameras.
    """

    def __init__(self, views: ViewSet, device="cpu"):
        self.views = views
        self.device = torch.device(device)
        cams = views.cameras
        self.K = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in cams], dtype=torch.float32, device=self.device)
        self.w, self.h = views.size
        self.set_cameras(cams)
        self._tables = {}
        self._table_of = torch.full((len(cams),), -1, dtype=torch.int64)
        for i, c in enumerate(cams):
            if c.distortion is not None:
                key = (c.fx, c.fy, c.cx, c.cy, tuple(c.distortion.as_array()))
                if key not in self._tables:
                    xy = c.normalized_coordinates(c.pixel_grid())
                    self._tables[key] = (len(self._tables), torch.tensor(xy, dtype=torch.float32, device=self.device))
                self._table_of[i] = self._tables[key][0]
        self._table_list = [v[1] for v in sorted(self._tables.values(), key=lambda x: x[0])]
        self.images = views.images.to(self.device)
        self.alpha = None if views.alpha is None else views.alpha.to(self.device)

    def set_cameras(self, cameras: Sequence[Camera]) -> None:
        """Draw rays from these poses (OpenCV c2w) from now on; the intrinsics
        and image sizes stay those of the views."""
        if len(cameras) != len(self.views):
            raise ValueError(f"{len(cameras)} cameras for {len(self.views)} views")
        self.c2w = torch.tensor(np.stack([c.c2w[:3] for c in cameras]), dtype=torch.float32, device=self.device)

    def rays_for(self, frame: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> RayBatch:
        """World rays through pixel centres ``(u, v)`` of frames ``frame`` (all (B,) int64)."""
        k = self.K[frame]
        xy = torch.stack([(u.to(torch.float32) - k[:, 2]) / k[:, 0], (v.to(torch.float32) - k[:, 3]) / k[:, 1]], 1)
        if self._table_list:
            tab = self._table_of.to(self.device)[frame]
            for t_id, table in enumerate(self._table_list):
                m = tab == t_id
                if bool(m.any()):
                    xy[m] = table[v[m] * self.w + u[m]]
        d_cam = torch.cat([xy, torch.ones_like(xy[:, :1])], 1)
        rot = self.c2w[frame, :, :3]
        d = torch.einsum("bij,bj->bi", rot, d_cam)
        d = d / d.norm(dim=1, keepdim=True)
        return RayBatch(self.c2w[frame, :, 3].contiguous(), d.contiguous())

    def sample(self, n: int, generator: torch.Generator, background: torch.Tensor) -> tuple[RayBatch, torch.Tensor]:
        """``n`` random rays and their target colours composited over ``background`` (n, 3)."""
        f = torch.randint(0, len(self.views), (n,), generator=generator).to(self.device)
        u = torch.randint(0, self.w, (n,), generator=generator).to(self.device)
        v = torch.randint(0, self.h, (n,), generator=generator).to(self.device)
        rgb = self.images[f, v, u].to(torch.float32) / 255.0
        if self.alpha is not None:
            a = self.alpha[f, v, u].to(torch.float32)[:, None] / 255.0
            rgb = rgb * a + background * (1 - a)
        return self.rays_for(f, u, v), rgb


def split_indices(n: int, holdout: str, splits: list | None = None) -> tuple[list, list]:
    """Train and test frame indices for ``every:N``, ``evenly:N`` or ``split``."""
    kind, _, arg = holdout.partition(":")
    if kind == "split":
        if not splits:
            raise InputError(
                None, "holdout 'split' needs a data set with its own test split", "use every:N or evenly:N"
            )
        test = [i for i, s in enumerate(splits) if s in ("test", "val")]
        train = [i for i, s in enumerate(splits) if s not in ("test", "val")]
        return train, test
    try:
        k = int(arg)
    except ValueError:
        raise InputError(
            None, f"holdout {holdout!r} is not every:N, evenly:N or split", "write it like every:10"
        ) from None
    if kind == "every":
        test = [i for i in range(n) if k > 0 and i % k == 0]
    elif kind == "evenly":
        test = sorted(set(np.round(np.linspace(0, n - 1, min(k, n))).astype(int).tolist())) if k > 0 else []
    else:
        raise InputError(None, f"holdout {holdout!r} is not every:N, evenly:N or split", "write it like every:10")
    test_set = set(test)
    return [i for i in range(n) if i not in test_set], test
