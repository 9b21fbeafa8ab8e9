"""One entry point for every capture format: :func:`open_scene` (or
:func:`open_source` with a :class:`SourceConfig`, the options every app that
reads a capture shares).

The format is detected from the folder (see :func:`detect_format`); each
reader returns a :class:`~perfception.geometry.scene.Scene` whose cameras are
camera-to-world in OpenCV axes and whose depth maps are float32 metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ...errors import InputError
from ...options import JsonConfig
from ..scene import Scene
from . import co3d, nerf, scannet, sens, sevenscenes, tum
from .common import DepthEncoding, parse_depth_encoding

FORMATS = ("scannet", "scannet-sens", "7scenes", "nerf", "co3d", "tum")

_WHAT = (
    "a ScanNet export (color/ pose/ intrinsic/), a ScanNet .sens file, a 7-Scenes/3DMatch folder "
    "(frame-XXXXXX.color.png ...), transforms*.json (NeRF/instant-ngp/nerfstudio), a CO3D sequence "
    "(frame_annotations.jgz) or a TUM RGB-D sequence (rgb.txt depth.txt groundtruth.txt)"
)


def detect_format(path) -> str:
    """Name the format of a folder (or file), or raise :class:`InputError`."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "does not exist", "check the path")
    if sens.find_sens(path) is not None:
        return "scannet-sens"
    if path.is_dir() and scannet.looks_like(path):
        return "scannet"
    if nerf.looks_like(path):
        return "nerf"
    if co3d.looks_like(path):
        return "co3d"
    if path.is_dir() and tum.looks_like(path):
        return "tum"
    if path.is_dir() and sevenscenes.looks_like(path):
        return "7scenes"
    raise InputError(path, "is not a capture format perfception reads", f"point it at {_WHAT}")


def open_scene(
    path,
    format: str | None = None,
    depth_encoding="mm",
    split: str | None = None,
    sequence: str | None = None,
    color_intrinsics=None,
) -> Scene:
    """Open a capture, detecting its format unless ``format`` is given.

    Args:
        path: the scene folder (or a ``.sens`` / ``transforms*.json`` file).
        format: one of :data:`FORMATS`, or None to detect.
        depth_encoding: 7-Scenes-style folders only: ``"mm"`` (value / 1000,
            default) or ``"sun3d"`` ((value >> 3) / 10000, label-fusion, 3DMatch).
        split: NeRF only: read just ``transforms_<split>.json``.
        sequence: CO3D only: the sequence name when ``path`` is a category folder.
        color_intrinsics: 7-Scenes-style folders only: the colour camera's
            3x3 K (or ``(fx, fy, cx, cy)``) when it differs from the depth
            camera's; colour is then resampled onto the depth camera.
    Returns:
        The lazily read :class:`Scene`.
    """
    path = Path(path)
    fmt = format or detect_format(path)
    if fmt == "scannet":
        return scannet.read(path)
    if fmt == "scannet-sens":
        found = sens.find_sens(path)
        if found is None:
            raise InputError(path, "holds no .sens file", "point it at a ScanNet .sens file")
        return sens.read(found)
    if fmt == "7scenes":
        return sevenscenes.read(path, parse_depth_encoding(depth_encoding), _as_K(color_intrinsics))
    if fmt == "nerf":
        return nerf.read(path, split)
    if fmt == "co3d":
        return co3d.read(path, sequence)
    if fmt == "tum":
        return tum.read(path)
    raise InputError(path, f"unknown format {fmt!r}", f"use one of {', '.join(FORMATS)}")


@dataclass(frozen=True)
class SourceConfig(JsonConfig):
    """Where a capture is and how to read it: the options every app that reads
    a capture shares.

    Attributes:
        path: the capture folder (or a .sens / transforms*.json file).
        format: the capture format (detected from the folder when not given).
        depth_encoding: 7-Scenes-style folders: mm (value / 1000) or sun3d
            ((value >> 3) / 10000; label-fusion, 3DMatch).
        color_intrinsics: 7-Scenes-style folders: the colour camera's
            fx,fy,cx,cy in pixels when it differs from the depth camera's
            (7-Scenes: 525,525,320,240); colour is resampled onto the depth camera.
        split: NeRF layouts: read only transforms_<split>.json.
        sequence: CO3D: the sequence name when the path is a category folder.
    """

    path: Path
    format: Literal["scannet", "scannet-sens", "7scenes", "nerf", "co3d", "tum"] | None = None
    depth_encoding: Literal["mm", "sun3d"] = "mm"
    color_intrinsics: tuple[float, float, float, float] | None = None
    split: str | None = None
    sequence: str | None = None

    def __post_init__(self):
        super().__post_init__()
        if self.color_intrinsics is not None:
            _as_K(self.color_intrinsics)

    def to_json(self) -> dict:
        return {
            "scene": str(self.path),
            "format": self.format,
            "depth_encoding": self.depth_encoding,
            "color_intrinsics": list(self.color_intrinsics) if self.color_intrinsics else None,
            "split": self.split,
            "sequence": self.sequence,
        }


def open_source(source: SourceConfig) -> Scene:
    """:func:`open_scene` with a :class:`SourceConfig`."""
    return open_scene(
        source.path,
        format=source.format,
        depth_encoding=source.depth_encoding,
        split=source.split,
        sequence=source.sequence,
        color_intrinsics=source.color_intrinsics,
    )


def _as_K(value):
    if value is None:
        return None
    import numpy as np

    v = np.asarray(value, dtype=np.float64)
    if v.shape == (4,):
        return np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1.0]])
    if v.shape != (3, 3):
        raise InputError(
            None,
            f"colour intrinsics must be 3x3 or (fx, fy, cx, cy), got shape {v.shape}",
            "pass four numbers fx,fy,cx,cy",
        )
    return v


__all__ = [
    "open_scene",
    "open_source",
    "SourceConfig",
    "detect_format",
    "FORMATS",
    "DepthEncoding",
    "parse_depth_encoding",
]
