"""One posed image with its optional depth, mask and 2D labels."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .camera import Camera


@dataclass(frozen=True)
class FrameFiles:
    """The source files of a frame (None where the format has none)."""

    color: Path | None = None
    depth: Path | None = None
    pose: Path | None = None
    mask: Path | None = None
    labels: Path | None = None

    def describe(self) -> dict:
        return {k: (str(v) if v is not None else None) for k, v in self.__dict__.items()}


@dataclass(frozen=True, eq=False)
class Frame:
    """A posed frame, all images registered to ``camera``.

    Attributes:
        index: position in its scene.
        name: the frame's name in the source (file stem or id).
        camera: intrinsics and camera-to-world pose, OpenCV axes (see :mod:`.camera`).
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 z-depth in metres, 0 where invalid; or None.
        mask: (H, W) bool, True on the foreground; or None.
        labels: (H, W) int32 2D label ids; or None.
        files: where each image came from.
        alpha: (H, W) float32 coverage in [0, 1] from an RGBA image (the
            colour is *not* premultiplied: composite with
            ``color * alpha + background * (1 - alpha)``); or None.
    """

    index: int
    name: str
    camera: Camera
    color: np.ndarray
    depth: np.ndarray | None = None
    mask: np.ndarray | None = None
    labels: np.ndarray | None = None
    files: FrameFiles = field(default_factory=FrameFiles)
    alpha: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.camera.width, self.camera.height

    def resized(self, width: int, height: int) -> Frame:
        """The frame at another resolution, intrinsics scaled to match.

        Colour uses area averaging when shrinking (linear when growing); depth,
        mask and labels use nearest neighbour so no depth is invented across
        edges and labels stay labels.
        """
        if (width, height) == self.size:
            return self
        shrink = width < self.camera.width
        interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR

        def nearest(a):
            if a is None:
                return None
            dt = a.dtype
            out = cv2.resize(
                a.astype(np.float32) if dt == np.bool_ else a, (width, height), interpolation=cv2.INTER_NEAREST
            )
            return out.astype(dt)

        return replace(
            self,
            camera=self.camera.scaled(width, height),
            color=cv2.resize(self.color, (width, height), interpolation=interp),
            depth=nearest(self.depth),
            mask=nearest(self.mask),
            labels=nearest(self.labels),
            alpha=None if self.alpha is None else cv2.resize(self.alpha, (width, height), interpolation=interp),
        )
