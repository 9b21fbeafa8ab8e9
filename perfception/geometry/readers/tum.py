"""TUM RGB-D sequences (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``).

Each colour image is associated with the depth image and the ground-truth
pose nearest in time, within ``max_dt`` seconds (0.02 s, as TUM's own
``associate.py``); colour frames without both are skipped and counted.
Ground truth is ``timestamp tx ty tz qx qy qz qw``, the pose of the colour
camera's optical centre in the world: camera-to-world, OpenCV axes. Depth is
uint16 / 5000 metres.

Intrinsics: a ``camera.txt`` in the folder (``fx fy cx cy [k1 k2 p1 p2 k3]``)
wins; otherwise the published calibration of the Freiburg camera named in the
folder name (freiburg1/2/3), else the ROS default (525, 525, 319.5, 239.5).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...errors import InputError
from ..camera import Camera, Distortion
from ..conventions import quaternion_to_matrix
from ..frame import FrameFiles
from ..scene import DEPTH_CONVENTION, SKIP_BAD_POSE, SKIP_MISSING, FrameRecord, Scene, SkippedFrame
from .common import DepthEncoding, accept_pose, require_file
from .image_loader import ImageFrameSource, load_image_frame
from .util import finish_scene

#: Published TUM RGB-D calibrations: fx, fy, cx, cy, (k1, k2, p1, p2, k3).
CALIBRATIONS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
    "default": ((525.0, 525.0, 319.5, 239.5), (0.0, 0.0, 0.0, 0.0, 0.0)),
}


def looks_like(root: Path) -> bool:
    return all((root / n).is_file() for n in ("rgb.txt", "depth.txt", "groundtruth.txt"))


def _read_list(path: Path, columns: int) -> list[list[str]]:
    require_file(path, "list file")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < columns:
            raise InputError(path, f"line {n} has {len(parts)} fields, expected {columns}", "check the file format")
        rows.append(parts)
    return rows


def _nearest(times: np.ndarray, t: float) -> int:
    i = int(np.searchsorted(times, t))
    if i == 0:
        return 0
    if i == len(times):
        return len(times) - 1
    return i if abs(times[i] - t) < abs(times[i - 1] - t) else i - 1


def _calibration(root: Path):
    cam_file = root / "camera.txt"
    if cam_file.is_file():
        vals = [float(v) for v in cam_file.read_text().split()]
        if len(vals) not in (4, 9):
            raise InputError(
                cam_file, f"holds {len(vals)} numbers", "write 'fx fy cx cy' optionally followed by 'k1 k2 p1 p2 k3'"
            )
        return tuple(vals[:4]), tuple(vals[4:]) or (0.0,) * 5, "camera.txt"
    m = re.search(r"freiburg[123]", root.name)
    key = m.group(0) if m else "default"
    k, d = CALIBRATIONS[key]
    return k, d, key


def read(root: Path, max_dt: float = 0.02) -> Scene:
    root = Path(root)
    rgb = _read_list(root / "rgb.txt", 2)
    depth = _read_list(root / "depth.txt", 2)
    gt = _read_list(root / "groundtruth.txt", 8)
    if not depth or not gt:
        raise InputError(root, "depth.txt or groundtruth.txt is empty", "the sequence needs depth and ground truth")
    dt = np.array([float(r[0]) for r in depth])
    gtt = np.array([float(r[0]) for r in gt])
    do, go = np.argsort(dt), np.argsort(gtt)
    dt, gtt = dt[do], gtt[go]
    depth = [depth[i] for i in do]
    gt = [gt[i] for i in go]
    (fx, fy, cx, cy), dist, calib = _calibration(root)
    import cv2

    first = root / rgb[0][1]
    require_file(first, "colour image")
    probe = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
    if probe is None:
        raise InputError(
            first, "cannot be decoded as an image (empty, truncated or corrupt)", "re-export or replace this file"
        )
    h, w = probe.shape[:2]
    source = ImageFrameSource(DepthEncoding.TUM)
    records, skipped = [], []
    for ts, rel in ((float(r[0]), r[1]) for r in rgb):
        name = f"{ts:.6f}"
        j = _nearest(dt, ts)
        k = _nearest(gtt, ts)
        if abs(dt[j] - ts) > max_dt:
            skipped.append(SkippedFrame(name, f"no depth within {max_dt} s", SKIP_MISSING))
            continue
        if abs(gtt[k] - ts) > max_dt:
            skipped.append(SkippedFrame(name, f"no ground-truth pose within {max_dt} s", SKIP_BAD_POSE))
            continue
        pose = quaternion_to_matrix(*(float(v) for v in gt[k][1:8]))
        if not accept_pose(pose, root / "groundtruth.txt", name, skipped):
            continue
        files = FrameFiles(color=root / rel, depth=root / depth[j][1], pose=root / "groundtruth.txt")
        cam = Camera(w, h, fx, fy, cx, cy, pose, Distortion(*dist))
        records.append(FrameRecord(name, cam, files, True, source))
    meta = {"calibration": calib, "max_dt_s": max_dt, "depth_units": DEPTH_CONVENTION + " (stored as uint16 / 5000)"}
    return finish_scene(root, "tum", records, load_image_frame, skipped, meta)
