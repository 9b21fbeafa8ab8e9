"""The loader shared by every format that stores one image file per frame."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ..frame import Frame
from ..scene import FrameRecord
from .common import DepthEncoding, check_same_size, read_color, read_depth_png, read_gray_u8

DepthReader = Callable[[Path], np.ndarray]


@dataclass(frozen=True)
class ImageFrameSource:
    """How to read one frame's image files (``FrameRecord.source``).

    Attributes:
        depth_encoding: decoding of 16-bit depth PNGs (ignored with ``depth_reader``).
        depth_reader: a custom depth decoder returning float32 metres (CO3D).
        resize_color_to_depth: ScanNet records colour at 1296x968 and depth at
            640x480 from nearly the same viewpoint; the colour image is
            resized to the depth resolution and both use the depth intrinsics
            (the registration ScanNet's own tools and PeRFception use).
        alpha_as_mask: an RGBA colour image's alpha becomes ``Frame.mask``.
        mask_threshold: mask/alpha values above this (in [0, 1]) are foreground.
        color_to_depth: a 2x3 affine map from depth-camera pixels to
            colour-camera pixels; when set, the colour image is resampled onto
            the depth camera (colour and depth cameras at the same pose with
            different intrinsics, e.g. 7-Scenes; the small baseline is ignored).
    """

    depth_encoding: DepthEncoding = DepthEncoding.MILLIMETRES
    depth_reader: DepthReader | None = None
    resize_color_to_depth: bool = False
    alpha_as_mask: bool = False
    mask_threshold: float = 0.5
    color_to_depth: tuple | None = None


def load_image_frame(index: int, rec: FrameRecord) -> Frame:
    """Read and validate a record's colour, depth, mask and label images."""
    src: ImageFrameSource = rec.source or ImageFrameSource()
    files = rec.files
    color, alpha = read_color(files.color, with_alpha=src.alpha_as_mask)
    if src.color_to_depth is not None:
        m = np.asarray(src.color_to_depth, dtype=np.float64).reshape(2, 3)
        color = cv2.warpAffine(
            color, m, rec.camera.size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )
    depth = None
    if files.depth is not None:
        depth = src.depth_reader(files.depth) if src.depth_reader else read_depth_png(files.depth, src.depth_encoding)
        if src.resize_color_to_depth and color.shape[:2] != depth.shape:
            _check_aspect(color.shape, depth.shape, files.color)
            color = cv2.resize(color, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        check_same_size(color.shape, depth.shape, files.depth)
    h, w = color.shape[:2]
    if (w, h) != rec.camera.size:
        raise InputError(
            files.color,
            f"the image is {w}x{h} but its intrinsics are for {rec.camera.width}x{rec.camera.height}",
            "make the intrinsics match the images (or resize the images)",
        )
    mask = None
    if alpha is not None:
        mask = alpha > src.mask_threshold
    if files.mask is not None:
        m = read_gray_u8(files.mask, "mask image")
        mask = _to_size(m, w, h).astype(np.float32) / (65535.0 if m.dtype == np.uint16 else 255.0) > src.mask_threshold
    labels = None
    if files.labels is not None:
        lab = read_gray_u8(files.labels, "label image")
        if lab.shape != (h, w):
            raise InputError(
                files.labels,
                f"the label image is {lab.shape[1]}x{lab.shape[0]}, the frame {w}x{h}",
                "labels must be registered to the colour image",
            )
        labels = lab.astype(np.int32)
    return Frame(index, rec.name, rec.camera, color, depth, mask, labels, files, alpha=alpha)


def _check_aspect(color_shape, depth_shape, path: Path) -> None:
    ac = color_shape[1] / color_shape[0]
    ad = depth_shape[1] / depth_shape[0]
    if abs(ac - ad) / ad > 0.05:
        raise InputError(
            path,
            f"colour is {color_shape[1]}x{color_shape[0]} and depth {depth_shape[1]}x{depth_shape[0]}: aspect ratios "
            "differ too much to register by resizing",
            "export colour and depth with the same field of view",
        )


def _to_size(img: np.ndarray, w: int, h: int) -> np.ndarray:
    if img.shape[:2] == (h, w):
        return img
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)


def color_to_depth_map(K_color: np.ndarray, K_depth: np.ndarray) -> tuple:
    """The 2x3 map from depth-camera pixels to colour-camera pixels for two
    cameras at one pose: ``u_c = fx_c (u_d - cx_d) / fx_d + cx_c``."""
    kc, kd = np.asarray(K_color, float), np.asarray(K_depth, float)
    sx, sy = kc[0, 0] / kd[0, 0], kc[1, 1] / kd[1, 1]
    return ((sx, 0.0, kc[0, 2] - sx * kd[0, 2]), (0.0, sy, kc[1, 2] - sy * kd[1, 2]))
