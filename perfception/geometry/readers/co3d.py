"""CO3D sequences (``frame_annotations.jgz``, gzipped JSON), and a writer for fixtures.

A CO3D category folder holds ``frame_annotations.jgz`` and one folder per
sequence; each annotation names its sequence and its image, mask and depth
paths (relative to the data set root, the category folder's parent). Open a
sequence by its folder (``apple/110_13051_23361``) or by the category folder
and a sequence name.

Cameras are PyTorch3D's: ``X_cam = X_world @ R + T`` with camera axes x left,
y up, z forward, and the focal length and principal point in NDC, either
``ndc_norm_image_bounds`` (x scaled by W/2, y by H/2) or ``ndc_isotropic``
(both by min(W, H)/2). Image sizes are ``[H, W]``. Here they become OpenCV
camera-to-world matrices and centre-origin pixel intrinsics.

Depth is a 16-bit PNG whose bits are float16 values, times
``scale_adjustment``, in the sequence's own (COLMAP) world units, masked by
its depth mask; so unlike the metric formats no metre range is enforced.
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ...io import atomic_path
from ..camera import Camera
from ..conventions import opencv_to_pytorch3d, pytorch3d_to_opencv
from ..frame import FrameFiles
from ..scene import SKIP_MISSING, FrameRecord, Scene, SkippedFrame
from .common import accept_pose, read_gray_u8
from .image_loader import ImageFrameSource, load_image_frame
from .util import finish_scene

ANNOTATIONS = "frame_annotations.jgz"
FORMATS = ("ndc_norm_image_bounds", "ndc_isotropic")


def locate(path: Path, sequence: str | None = None) -> tuple[Path, str | None] | None:
    """``(category_folder, sequence_name)`` for a path, or None if it is not CO3D."""
    path = Path(path)
    if (path / ANNOTATIONS).is_file():
        return path, sequence
    if (path.parent / ANNOTATIONS).is_file():
        return path.parent, sequence or path.name
    return None


def looks_like(path: Path) -> bool:
    return locate(path) is not None


def load_annotations(path: Path) -> list[dict]:
    try:
        with gzip.open(path, "rt") as f:
            data = json.load(f)
    except (OSError, EOFError, ValueError) as e:  # gzip, JSON and UTF-8 errors alike
        raise InputError(path, f"cannot be read as gzipped JSON ({e})", "download the annotations again") from None
    if not isinstance(data, list):
        raise InputError(path, "is not a list of frame annotations", "point the reader at CO3D's frame_annotations.jgz")
    return data


def intrinsics_from_ndc(focal, principal, size_hw, fmt: str, path: Path) -> tuple[float, float, float, float]:
    """NDC focal length and principal point -> (fx, fy, cx, cy) in centre-origin pixels."""
    h, w = float(size_hw[0]), float(size_hw[1])
    if fmt == "ndc_norm_image_bounds":
        sx, sy = w / 2.0, h / 2.0
    elif fmt == "ndc_isotropic":
        sx = sy = min(w, h) / 2.0
    else:
        raise InputError(path, f"unknown intrinsics_format {fmt!r}", f"expected one of {', '.join(FORMATS)}")
    fx, fy = float(focal[0]) * sx, float(focal[1]) * sy
    cx = w / 2.0 - float(principal[0]) * sx
    cy = h / 2.0 - float(principal[1]) * sy
    # NDC +-1 is the image border, so these are corner-origin; ours are centre-origin.
    return fx, fy, cx - 0.5, cy - 0.5


def ndc_from_intrinsics(cam: Camera, fmt: str) -> tuple[list[float], list[float]]:
    """Inverse of :func:`intrinsics_from_ndc`: (focal_length, principal_point) in NDC."""
    w, h = float(cam.width), float(cam.height)
    if fmt == "ndc_norm_image_bounds":
        sx, sy = w / 2.0, h / 2.0
    else:
        sx = sy = min(w, h) / 2.0
    cx, cy = cam.cx + 0.5, cam.cy + 0.5
    return [cam.fx / sx, cam.fy / sy], [(w / 2.0 - cx) / sx, (h / 2.0 - cy) / sy]


def _depth_reader(scale: float, mask_path: Path | None):
    def read_depth(path: Path) -> np.ndarray:
        raw = read_gray_u8(path, "depth image")
        if raw.dtype != np.uint16:
            raise InputError(
                path,
                f"CO3D depth must be a 16-bit PNG holding float16 bits, this one is {raw.dtype}",
                "use CO3D's depth PNGs as shipped",
            )
        depth = raw.view(np.float16).astype(np.float32) * scale
        depth[~np.isfinite(depth)] = 0.0
        if mask_path is not None and mask_path.is_file():
            m = read_gray_u8(mask_path, "depth mask")
            if m.shape == depth.shape:
                depth = depth * (m > 0)
        return depth

    return read_depth


def _resolve(category: Path, rel: str | None) -> Path | None:
    if not rel:
        return None
    for base in (category.parent, category):
        p = base / rel
        if p.exists():
            return p
    return category.parent / rel


def read(path: Path, sequence: str | None = None) -> Scene:
    loc = locate(Path(path), sequence)
    if loc is None:
        raise InputError(
            path, f"no {ANNOTATIONS} here or in the parent folder", "point the reader at a CO3D sequence folder"
        )
    category, seq = loc
    ann_path = category / ANNOTATIONS
    anns = load_annotations(ann_path)
    names = sorted({a.get("sequence_name") for a in anns})
    if seq is None:
        if len(names) != 1:
            raise InputError(
                category,
                f"the category holds {len(names)} sequences",
                f"pass a sequence name (for example {names[0]!r}) or the sequence folder",
            )
        seq = names[0]
    mine = sorted((a for a in anns if a.get("sequence_name") == seq), key=lambda a: a.get("frame_number", 0))
    if not mine:
        raise InputError(ann_path, f"no frame of sequence {seq!r}", f"choose one of {', '.join(map(str, names[:5]))}")
    records, skipped = [], []
    for a in mine:
        name = f"{int(a.get('frame_number', len(records))):06d}"
        try:
            vp, img = a["viewpoint"], a["image"]
            fx, fy, cx, cy = intrinsics_from_ndc(
                vp["focal_length"],
                vp["principal_point"],
                img["size"],
                vp.get("intrinsics_format", "ndc_norm_image_bounds"),
                ann_path,
            )
            c2w = pytorch3d_to_opencv(np.array(vp["R"]), np.array(vp["T"]))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(
                ann_path, f"frame {name} of {seq}: malformed annotation ({e})", "use CO3D's annotation files as shipped"
            ) from None
        if not accept_pose(c2w, ann_path, name, skipped):
            continue
        color = _resolve(category, img.get("path"))
        if color is None or not color.is_file():
            skipped.append(SkippedFrame(name, f"image {img.get('path')} is missing", SKIP_MISSING))
            continue
        depth_ann = a.get("depth") or {}
        depth = _resolve(category, depth_ann.get("path"))
        if depth is not None and not depth.is_file():
            depth = None
        mask = _resolve(category, (a.get("mask") or {}).get("path"))
        if mask is not None and not mask.is_file():
            mask = None
        src = ImageFrameSource(
            depth_reader=_depth_reader(
                float(depth_ann.get("scale_adjustment", 1.0)), _resolve(category, depth_ann.get("mask_path"))
            )
        )
        h, w = int(img["size"][0]), int(img["size"][1])
        cam = Camera(w, h, fx, fy, cx, cy, c2w)
        records.append(
            FrameRecord(
                name, cam, FrameFiles(color=color, depth=depth, mask=mask, pose=ann_path), depth is not None, src
            )
        )
    meta = {
        "category": category.name,
        "sequence": seq,
        "source_convention": "PyTorch3D (X_cam = X_world @ R + T, x left, y up), NDC intrinsics (converted)",
        "depth_units": "float32 z-depth in the sequence's world units (COLMAP scale), 0 = invalid",
    }
    return finish_scene(category / seq, "co3d", records, load_image_frame, skipped, meta)


def annotation_for(
    cam: Camera,
    sequence: str,
    frame_number: int,
    image_rel: str,
    fmt: str = "ndc_norm_image_bounds",
    depth_rel: str | None = None,
    depth_scale: float = 1.0,
    mask_rel: str | None = None,
) -> dict:
    """A CO3D frame annotation for a camera (the inverse of the reader)."""
    R, T = opencv_to_pytorch3d(cam.c2w)
    focal, principal = ndc_from_intrinsics(cam, fmt)
    a = {
        "sequence_name": sequence,
        "frame_number": frame_number,
        "frame_timestamp": float(frame_number) / 30.0,
        "image": {"path": image_rel, "size": [cam.height, cam.width]},
        "viewpoint": {
            "R": R.tolist(),
            "T": T.tolist(),
            "focal_length": focal,
            "principal_point": principal,
            "intrinsics_format": fmt,
        },
        "meta": {"frame_type": "test_known"},
    }
    if depth_rel:
        a["depth"] = {"path": depth_rel, "scale_adjustment": depth_scale, "mask_path": None}
    if mask_rel:
        a["mask"] = {"path": mask_rel, "mass": None}
    return a


def write_annotations(path: Path, annotations: Sequence[dict]) -> None:
    with atomic_path(path) as tmp, gzip.open(tmp, "wt") as f:
        json.dump(list(annotations), f)


def encode_depth_png(depth: np.ndarray, path: Path, scale: float = 1.0) -> None:
    """Write depth as CO3D does: float16 bits in a 16-bit PNG (value / scale)."""
    bits = (np.asarray(depth, dtype=np.float32) / scale).astype(np.float16).view(np.uint16)
    cv2.imwrite(str(path), bits)
