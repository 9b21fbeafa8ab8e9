"""7-Scenes / 3DMatch / SUN3D-style frame folders.

Layout::

    camera-intrinsics.txt (or camera-intrinsics.depth.txt / .color.txt)   3x3 K
    frame-XXXXXX.color.jpg|png    colour (same size as depth)
    frame-XXXXXX.depth.png        uint16 depth; encoding: millimetres (default)
                                  or SUN3D bit-shifted ((v >> 3) / 10000 m)
    frame-XXXXXX.pose.txt         4x4 camera-to-world, OpenCV axes
    frame-XXXXXX.segm.png         optional 2D labels (label-fusion)

Frames whose pose is not finite are skipped and counted.

Colour and depth cameras: when the folder has both
``camera-intrinsics.depth.txt`` and ``camera-intrinsics.color.txt``, or when
``color_intrinsics`` is given, the colour images are resampled onto the depth
camera (same pose, the depth intrinsics for both). 7-Scenes ships no colour
calibration; its Kinect v1 colour camera is near fx = fy = 525 px while the
depth camera is 585 px, which blurs a photometric fit by ~10 % of scale if
ignored (see bench/fit_quality.py).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...errors import InputError
from ..camera import Camera
from ..frame import FrameFiles
from ..scene import DEPTH_CONVENTION, FrameRecord, Scene
from .common import DepthEncoding, accept_pose, read_matrix, require_file
from .image_loader import ImageFrameSource, color_to_depth_map, load_image_frame
from .util import finish_scene

INTRINSICS_FILES = ("camera-intrinsics.txt", "camera-intrinsics.depth.txt", "camera-intrinsics.color.txt")
_FRAME = re.compile(r"^(frame-\d+)\.color\.(jpg|jpeg|png)$", re.IGNORECASE)


def looks_like(root: Path) -> bool:
    return root.is_dir() and any(_FRAME.match(p.name) for p in root.iterdir())


def read(
    root: Path, depth_encoding: DepthEncoding = DepthEncoding.MILLIMETRES, color_intrinsics: np.ndarray | None = None
) -> Scene:
    import cv2

    root = Path(root)
    intr = next((root / n for n in INTRINSICS_FILES if (root / n).is_file()), None)
    if intr is None:
        raise InputError(
            root,
            "no camera-intrinsics.txt in the folder",
            "write the 3x3 intrinsic matrix there (7-Scenes' nominal one is 585 0 320 / 0 585 240 / 0 0 1)",
        )
    K = read_matrix(intr, (3, 3), "intrinsics")
    color_file = root / "camera-intrinsics.color.txt"
    if color_intrinsics is None and intr.name == "camera-intrinsics.depth.txt" and color_file.is_file():
        color_intrinsics = read_matrix(color_file, (3, 3), "colour intrinsics")
    registration = None if color_intrinsics is None else color_to_depth_map(np.asarray(color_intrinsics), K)
    frames = sorted((m.group(1), root / m.group(0)) for m in (_FRAME.match(p.name) for p in root.iterdir()) if m)
    probe = cv2.imread(str(frames[0][1]), cv2.IMREAD_UNCHANGED)
    if probe is None:
        raise InputError(
            frames[0][1],
            "cannot be decoded as an image (empty, truncated or corrupt)",
            "re-export or replace this file",
        )
    height, width = probe.shape[:2]
    source = ImageFrameSource(depth_encoding, color_to_depth=registration)
    records, skipped = [], []
    any_depth = False
    for stem, color in frames:
        pose_file = root / f"{stem}.pose.txt"
        pose = read_matrix(pose_file, (4, 4), "pose")
        if not accept_pose(pose, pose_file, stem, skipped):
            continue
        depth = root / f"{stem}.depth.png"
        depth = (
            require_file(depth, "depth image", f"every frame needs {stem}.depth.png")
            if depth.exists() or any_depth
            else None
        )
        any_depth = any_depth or depth is not None
        segm = root / f"{stem}.segm.png"
        files = FrameFiles(color=color, depth=depth, pose=pose_file, labels=segm if segm.is_file() else None)
        cam = Camera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], pose)
        records.append(FrameRecord(stem, cam, files, depth is not None, source))
    meta = {"intrinsics_file": intr.name, "depth_encoding": depth_encoding.value}
    if registration is not None:
        meta["registration"] = "colour resampled onto the depth camera from colour intrinsics " + " ".join(
            f"{v:.3f}" for v in np.asarray(color_intrinsics).ravel()[[0, 4, 2, 5]]
        )
    if any_depth:
        meta["depth_units"] = DEPTH_CONVENTION + f" (stored as {depth_encoding.description})"
    return finish_scene(root, "7scenes", records, load_image_frame, skipped, meta)
