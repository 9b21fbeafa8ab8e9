"""Reading and validating the pieces every format shares: images, depth
maps, pose and intrinsics text files.

Every check raises :class:`~perfception.errors.InputError` naming the file,
the problem and the likely fix; nothing here guesses silently.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ..camera import Camera
from ..conventions import rigidity_error
from .image_file import read_image

#: Largest rotation/last-row error accepted as text rounding of a rigid pose.
RIGID_TOLERANCE = 1e-2
#: A scan's median depth outside this range (metres) means a wrong unit.
PLAUSIBLE_MEDIAN_DEPTH_M = (0.05, 20.0)


class DepthEncoding(str, enum.Enum):
    """How a 16-bit depth PNG encodes metres."""

    #: value / 1000 (ScanNet, 7-Scenes, most RGB-D sensors).
    MILLIMETRES = "mm"
    #: (value >> 3) / 10000: SUN3D / 3DMatch / label-fusion bit-shifted 0.1 mm.
    SUN3D = "sun3d"
    #: value / 5000 (TUM RGB-D).
    TUM = "tum"

    def decode(self, raw: np.ndarray) -> np.ndarray:
        """16-bit values -> float32 metres, 0 where invalid.

        0 is invalid in every encoding; 65535 is too for the linear ones
        (7-Scenes marks missing depth with it, and no sensor these formats
        come from reaches 65 m or 13 m).
        """
        raw = raw.astype(np.uint16)
        if self is DepthEncoding.SUN3D:
            return (raw >> 3).astype(np.float32) / 10000.0
        scale = 1000.0 if self is DepthEncoding.MILLIMETRES else 5000.0
        out = raw.astype(np.float32) / scale
        out[raw == 65535] = 0.0
        return out

    def encode(self, depth_m: np.ndarray) -> np.ndarray:
        """Metres -> the 16-bit values this encoding stores (0 stays 0)."""
        d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        if self is DepthEncoding.MILLIMETRES:
            v = np.round(d * 1000.0)
        elif self is DepthEncoding.SUN3D:
            v = np.round(d * 10000.0) * 8
        else:
            v = np.round(d * 5000.0)
        return np.clip(v, 0, 65535).astype(np.uint16)

    @property
    def description(self) -> str:
        return {
            "mm": "uint16 PNG, millimetres (value / 1000)",
            "sun3d": "uint16 PNG, SUN3D bit-shifted 0.1 mm ((value >> 3) / 10000)",
            "tum": "uint16 PNG, value / 5000 (TUM)",
        }[self.value]


def parse_depth_encoding(value) -> DepthEncoding:
    if isinstance(value, DepthEncoding):
        return value
    try:
        return DepthEncoding(str(value).lower())
    except ValueError:
        choices = ", ".join(e.value for e in DepthEncoding)
        raise InputError(None, f"unknown depth encoding {value!r}", f"use one of {choices}") from None


def require_file(path: Path, what: str, fix: str = "") -> Path:
    if not path.is_file():
        raise InputError(path, f"the {what} is missing", fix or "check that the folder is complete")
    return path


def read_color(path: Path, with_alpha: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Read an 8- or 16-bit colour image as uint8 RGB (H, W, 3).

    Returns ``(rgb, alpha)``; alpha is a float32 (H, W) in [0, 1] when the
    file has one and ``with_alpha`` is set, else None.
    """
    path = Path(path)
    require_file(path, "colour image")
    img = read_image(path, "colour image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(
            path, f"colour images must be 8- or 16-bit, this one is {img.dtype}", "convert it to 8-bit PNG or JPEG"
        )
    alpha = None
    if img.ndim == 2:
        rgb = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        if with_alpha:
            alpha = img[:, :, 3].astype(np.float32) / 255.0
    else:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(rgb), alpha


def read_gray_u8(path: Path, what: str) -> np.ndarray:
    """A single-channel 8/16-bit image (mask or label map) as it is stored."""
    require_file(path, what)
    img = read_image(path, what)
    if img.ndim == 3:
        img = img[:, :, 0]
    return img


def read_depth_png(path: Path, encoding: DepthEncoding) -> np.ndarray:
    """A 16-bit depth PNG -> float32 metres (0 = invalid); validated.

    Raises :class:`InputError` (or :class:`EmptyDepthError`) if the file is not
    a single-channel 16-bit image, holds no valid pixel, or its median depth is
    implausible for the encoding (a wrong unit).
    """
    path = Path(path)
    require_file(path, "depth image")
    raw = read_image(path, "depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputError(
            path,
            f"a depth image must be single-channel 16-bit, this one is {raw.dtype} with shape {raw.shape}",
            "point the reader at the raw depth PNGs, not a visualisation",
        )
    depth = encoding.decode(raw)
    check_depth(depth, path, encoding)
    return depth


class EmptyDepthError(InputError):
    """A depth map with no valid pixel."""


def check_depth(depth: np.ndarray, path: Path, encoding: DepthEncoding | None = None) -> None:
    """Reject a depth map that is empty or whose median says the unit is wrong."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        raise EmptyDepthError(
            path, "the depth image has no valid pixel (all zero)", "drop this frame or check the depth export"
        )
    med = float(np.median(valid))
    lo, hi = PLAUSIBLE_MEDIAN_DEPTH_M
    if not lo <= med <= hi:
        how = f" decoded as {encoding.description}" if encoding is not None else ""
        hint = "choose the depth encoding that matches the sensor (mm, sun3d or tum)"
        if encoding is DepthEncoding.MILLIMETRES and med > hi:
            hint = "this looks like the SUN3D bit-shifted encoding: set ${depth_encoding} to sun3d"
        raise InputError(
            path,
            f"median depth is {med:.3g} m{how}, outside the plausible {lo}-{hi} m: the depth unit looks wrong",
            hint,
        )


def read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """A whitespace-separated text matrix of the given shape (float64)."""
    require_file(path, what)
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise InputError(
            path, f"the {what} is not a text matrix of numbers ({e})", f"it must hold a {shape[0]}x{shape[1]} matrix"
        ) from None
    if m.size != shape[0] * shape[1]:
        raise InputError(
            path, f"the {what} holds {m.size} numbers, expected a {shape[0]}x{shape[1]} matrix", "check the file"
        )
    return m.reshape(shape)


@dataclass(frozen=True)
class PoseCheck:
    """Outcome of checking a pose: ``ok``, or why not; ``lost`` when it is not
    finite (a tracker's lost frame: skipped and counted, not an error)."""

    ok: bool
    reason: str = ""
    lost: bool = False


def check_pose(m: np.ndarray) -> PoseCheck:
    if not np.all(np.isfinite(m)):
        return PoseCheck(False, "pose is not finite (inf/nan: the tracker lost this frame)", lost=True)
    err = rigidity_error(m)
    if err > RIGID_TOLERANCE:
        return PoseCheck(False, f"pose is not a rigid transform (error {err:.3g})")
    return PoseCheck(True)


def accept_pose(m: np.ndarray, path: Path, name: str, skipped: list) -> bool:
    """The readers' pose rule: True for a finite rigid camera-to-world pose;
    a lost (non-finite) one appends a :class:`~..scene.SkippedFrame` named
    ``name`` to ``skipped`` and returns False; any other defect raises an
    :class:`InputError` naming ``path``."""
    from ..scene import SKIP_BAD_POSE, SkippedFrame

    check = check_pose(m)
    if check.lost:
        skipped.append(SkippedFrame(name, check.reason, SKIP_BAD_POSE))
        return False
    if not check.ok:
        require_valid_pose(m, path)
    return True


def require_valid_pose(m: np.ndarray, path: Path) -> np.ndarray:
    """Raise unless ``m`` is a finite rigid 4x4 camera-to-world matrix."""
    res = check_pose(m)
    if not res.ok:
        raise InputError(
            path, res.reason, "poses must be finite rigid 4x4 camera-to-world matrices; fix or remove this frame"
        )
    return m


def intrinsics_problem(cam: Camera) -> str | None:
    """Why a camera's intrinsics are unusable, or None: the size must be
    whole positive pixels, the focal lengths finite and positive, the
    principal point finite and inside the image (centre-origin pixels:
    ``[-0.5, W - 0.5]``), the distortion finite."""
    if cam.width < 1 or cam.height < 1:
        return f"image size {cam.width} x {cam.height} is not positive"
    for name, v in (("fx", cam.fx), ("fy", cam.fy)):
        if not (np.isfinite(v) and v > 0):
            return f"focal length {name} = {v!r} is not a finite positive number of pixels"
    for name, v, side in (("cx", cam.cx, cam.width), ("cy", cam.cy, cam.height)):
        if not (np.isfinite(v) and -0.5 <= v <= side - 0.5):
            return f"principal point {name} = {v + 0.5!r} (from the image corner) is not inside the {side}-pixel image"
    if cam.distortion is not None and not np.all(np.isfinite(cam.distortion.as_array())):
        return "the distortion coefficients are not finite"
    return None


def checked_camera(size, fx, fy, cx, cy, c2w, distortion, path: Path, where: str) -> Camera:
    """A :class:`Camera` (centre-origin intrinsics) whose intrinsics pass
    :func:`intrinsics_problem`, else an :class:`InputError` naming the file and frame."""
    cam = Camera(size[0], size[1], fx, fy, cx, cy, c2w, distortion)
    problem = intrinsics_problem(cam)
    if problem is not None:
        raise InputError(path, f"{where}: {problem}", "fix the camera intrinsics")
    return cam


def check_same_size(color_shape, depth_shape, path: Path) -> None:
    if tuple(color_shape[:2]) != tuple(depth_shape[:2]):
        raise InputError(
            path,
            f"depth is {depth_shape[1]}x{depth_shape[0]} but the colour image is {color_shape[1]}x{color_shape[0]}",
            "colour and depth must be registered at the same resolution; resize one of them",
        )
