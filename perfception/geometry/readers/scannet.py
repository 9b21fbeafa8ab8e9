"""ScanNet export folders (the output of ScanNet's ``reader.py``).

Layout::

    color/<id>.jpg            colour, usually 1296x968
    depth/<id>.png            uint16 millimetres, 640x480
    pose/<id>.txt             4x4 camera-to-world, OpenCV axes; -inf where lost
    intrinsic/intrinsic_color.txt, intrinsic_depth.txt   4x4 (K in the top-left)
    label-filt/<id>.png       optional 2D labels (NYU40 ids after mapping)

Registration: colour is resized to the depth resolution and both use the
depth intrinsics (see :class:`~.image_loader.ImageFrameSource`). Frames whose
pose is not finite are skipped and counted, as real ScanNet has them.
"""

from __future__ import annotations

from pathlib import Path

import cv2

from ...errors import InputError
from ..camera import Camera
from ..frame import FrameFiles
from ..scene import DEPTH_CONVENTION, FrameRecord, Scene
from .common import DepthEncoding, accept_pose, read_matrix, require_file
from .image_loader import ImageFrameSource, load_image_frame
from .util import finish_scene, numeric_stem_key

COLOR_EXTS = (".jpg", ".jpeg", ".png")
LABEL_DIRS = ("label-filt", "label")


def looks_like(root: Path) -> bool:
    return (root / "color").is_dir() and (root / "pose").is_dir() and (root / "intrinsic").is_dir()


def read(root: Path) -> Scene:
    root = Path(root)
    color_files = sorted(
        (p for p in (root / "color").iterdir() if p.suffix.lower() in COLOR_EXTS), key=numeric_stem_key
    )
    if not color_files:
        raise InputError(root / "color", "no colour images (.jpg/.png) in the folder", "export the colour frames")
    depth_dir = root / "depth"
    has_depth = depth_dir.is_dir()
    intr_name = "intrinsic_depth.txt" if has_depth else "intrinsic_color.txt"
    K = read_matrix(root / "intrinsic" / intr_name, (4, 4), "intrinsics")[:3, :3]
    size_probe = (depth_dir / f"{color_files[0].stem}.png") if has_depth else color_files[0]
    require_file(size_probe, "depth image" if has_depth else "colour image")
    probe = cv2.imread(str(size_probe), cv2.IMREAD_UNCHANGED)
    if probe is None:
        raise InputError(
            size_probe, "cannot be decoded as an image (empty, truncated or corrupt)", "re-export or replace this file"
        )
    height, width = probe.shape[:2]
    label_dir = next((root / d for d in LABEL_DIRS if (root / d).is_dir()), None)
    source = ImageFrameSource(DepthEncoding.MILLIMETRES, resize_color_to_depth=True)

    records, skipped = [], []
    for cf in color_files:
        fid = cf.stem
        pose_file = root / "pose" / f"{fid}.txt"
        pose = read_matrix(pose_file, (4, 4), "pose")
        if not accept_pose(pose, pose_file, fid, skipped):
            continue
        depth_file = depth_dir / f"{fid}.png" if has_depth else None
        if depth_file is not None:
            require_file(depth_file, "depth image", "every colour frame needs depth/<id>.png")
        label_file = None
        if label_dir is not None and (label_dir / f"{fid}.png").is_file():
            label_file = label_dir / f"{fid}.png"
        cam = Camera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], pose)
        files = FrameFiles(color=cf, depth=depth_file, pose=pose_file, labels=label_file)
        records.append(FrameRecord(fid, cam, files, has_depth, source))
    meta = {"intrinsics_file": intr_name, "registration": "colour resized to the depth resolution, depth intrinsics"}
    if has_depth:
        meta["depth_units"] = DEPTH_CONVENTION + " (stored as uint16 millimetres)"
    return finish_scene(root, "scannet", records, load_image_frame, skipped, meta)
