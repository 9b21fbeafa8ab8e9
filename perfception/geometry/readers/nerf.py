"""NeRF / instant-ngp / nerfstudio ``transforms*.json``.

Read: ``camera_angle_x`` (and ``camera_angle_y``) or ``fl_x fl_y cx cy w h``,
at the top level or per frame; distortion ``k1 k2 (k3) p1 p2``; per frame
``file_path`` (extension optional, ``.png`` tried), ``transform_matrix``
camera-to-world in OpenGL/Blender axes, optional ``depth_file_path`` (uint16
millimetres) and ``mask_path``; an RGBA image's alpha becomes the mask.

Conversions, done here once: poses to OpenCV axes (y and z flipped), and the
principal point from corner-origin pixel coordinates (nerfstudio's) to
centre-origin ones (ours), i.e. ``cx_ours = cx - 0.5``. Frames whose image is
missing, or that list an image already listed, are skipped and counted.
Every path must stay inside the capture folder; every number must be a
finite JSON number, focal lengths positive and the principal point inside
the image.

The writer (:func:`write_transforms`) does the inverse and is what the
synthetic object scenes and ``apps/render.py`` camera files use.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...io import read_json, write_text_atomic
from ...run.output import require_complete
from ..camera import Camera, Distortion
from ..conventions import opencv_to_opengl, opengl_to_opencv
from ..frame import FrameFiles
from ..scene import DEPTH_CONVENTION, SKIP_DUPLICATE_FRAME, SKIP_MISSING, FrameRecord, Scene, SkippedFrame
from .common import DepthEncoding, accept_pose, checked_camera, require_valid_pose
from .image_file import read_image
from .image_loader import ImageFrameSource, load_image_frame
from .util import finish_scene

SPLITS = ("train", "val", "test")
IMAGE_EXTS = ("", ".png", ".jpg", ".jpeg", ".PNG", ".JPG")


def transforms_files(root: Path, split: str | None = None) -> list[tuple[str, Path]]:
    """The ``(split, file)`` pairs to read: ``transforms.json`` alone, or the per-split files."""
    root = Path(root)
    if root.is_file() and root.suffix == ".json":
        name = root.stem
        return [(name.split("_", 1)[1] if "_" in name else "all", root)]
    single = root / "transforms.json"
    if single.is_file() and split is None:
        return [("all", single)]
    wanted = [split] if split else list(SPLITS)
    return [(s, root / f"transforms_{s}.json") for s in wanted if (root / f"transforms_{s}.json").is_file()]


def looks_like(root: Path) -> bool:
    return bool(transforms_files(root))


def _load_json(path: Path) -> dict:
    require_complete(path, "cameras")
    data = read_json(path, "transforms file", "fix or regenerate the file, or point the reader at the transforms.json")
    if not isinstance(data.get("frames"), list):
        raise InputError(
            path, "has no 'frames' list", "a transforms file needs a 'frames' list of {file_path, transform_matrix}"
        )
    return data


def _image_size(path: Path) -> tuple[int, int]:
    img = read_image(path, "image")
    return img.shape[1], img.shape[0]


def _number(value, key: str, path: Path, where: str) -> float:
    """A JSON number (not a bool, a string or a list), else an InputError naming the key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"{where}: {key} is {value!r}, not a number", f"write {key} as a JSON number")
    return float(value)


def _intrinsics(
    d: dict, top: dict, size: tuple[int, int], path: Path, where: str
) -> tuple[float, float, float, float, Distortion | None]:
    def get(key):
        v = d.get(key, top.get(key))
        return None if v is None else _number(v, key, path, where)

    w, h = size
    if get("fl_x") is not None:
        fx = get("fl_x")
        fy = get("fl_y") if get("fl_y") is not None else fx
    elif get("camera_angle_x") is not None:
        ax, ay = get("camera_angle_x"), get("camera_angle_y")
        for key, a in (("camera_angle_x", ax), ("camera_angle_y", ay)):
            if a is not None and not 0 < a < math.pi:
                raise InputError(path, f"{where}: {key} = {a!r} is not a field of view in (0, pi) radians", "fix it")
        fx = 0.5 * w / math.tan(0.5 * ax)
        fy = 0.5 * h / math.tan(0.5 * ay) if ay is not None else fx
    else:
        raise InputError(
            path, "no focal length: neither fl_x nor camera_angle_x is given", "add camera_angle_x or fl_x/fl_y/cx/cy"
        )
    cx = get("cx") if get("cx") is not None else w / 2.0
    cy = get("cy") if get("cy") is not None else h / 2.0
    model = d.get("camera_model", top.get("camera_model"))
    if model not in (None, "OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        raise InputError(
            path, f"camera model {model!r} is not supported", "use a pinhole or OPENCV (radial-tangential) camera"
        )
    dist = Distortion(*(get(k) or 0.0 for k in ("k1", "k2", "p1", "p2", "k3")))
    return fx, fy, cx - 0.5, cy - 0.5, dist


def _frame(fr, i: int, path: Path) -> tuple[str, np.ndarray]:
    """A frame's ``file_path`` and its 4x4 camera-to-world matrix (as
    stored: OpenGL axes), checked for shape and numbers; the transforms
    file's one parser of a frame."""
    if not isinstance(fr, dict):
        raise InputError(
            path,
            f"frame {i} is {type(fr).__name__} {fr!r:.40}, not an object",
            "each frame is an object {file_path, transform_matrix, ...}",
        )
    fp = fr.get("file_path")
    if fp is None or "transform_matrix" not in fr:
        raise InputError(path, f"frame {i} lacks file_path or transform_matrix", "every frame needs both")
    if not isinstance(fp, str) or not fp.strip():
        raise InputError(path, f"frame {i}: file_path is {fp!r}, not a file name", "write file_path as a relative path")
    try:
        m = np.array(fr["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(
            path, f"frame {fp}: transform_matrix is not a matrix of numbers", "write 4x4 camera-to-world matrices"
        ) from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0, 0, 0, 1]])
    if m.shape != (4, 4):
        raise InputError(
            path, f"frame {fp}: transform_matrix is {m.shape}, not 4x4", "write 4x4 camera-to-world matrices"
        )
    return fp, m


def _size(fr: dict, top: dict, path: Path, where: str) -> tuple[int, int] | None:
    """The frame's (w, h) from the file, or None when it gives none."""
    w, h = fr.get("w", top.get("w")), fr.get("h", top.get("h"))
    if w is None or h is None:
        return None
    w, h = _number(w, "w", path, where), _number(h, "h", path, where)
    if w != int(w) or h != int(h) or w < 1 or h < 1:
        raise InputError(path, f"{where}: image size {w:g} x {h:g} is not positive whole pixels", "fix w and h")
    return int(w), int(h)


def inside(base: Path, relative: str, path: Path, what: str) -> Path:
    """``base / relative`` for a path that stays inside ``base`` (written
    relative, without ``..`` going above it); a path that leaves the capture
    (absolute, or ``../``) is refused: a capture's files are its own."""
    rel = Path(relative)
    parts = [p for p in rel.parts if p not in ("", ".")]
    depth = 0
    for part in parts:
        depth += -1 if part == ".." else 1
        if depth < 0:
            break
    if rel.is_absolute() or depth < 0:
        raise InputError(
            path,
            f"the {what} path {relative!r} leaves the capture folder",
            "give paths relative to the capture, inside it",
        )
    return base / rel


def _resolve_image(base: Path, file_path: str, path: Path) -> Path | None:
    p = inside(base, file_path, path, "image")
    for ext in IMAGE_EXTS:
        q = Path(str(p) + ext)
        if q.is_file():
            return q
    return None


def read(root: Path, split: str | None = None) -> Scene:
    root = Path(root)
    files = transforms_files(root, split)
    if not files:
        raise InputError(
            root,
            f"no transforms{'_' + split if split else ''}.json here",
            "point the reader at the folder holding transforms*.json",
        )
    records, skipped, splits = [], [], []
    size_cache: dict = {}
    seen: dict = {}
    for split_name, tf in files:
        top = _load_json(tf)
        base = tf.parent
        for i, fr in enumerate(top["frames"]):
            fp, m = _frame(fr, i, tf)
            name = Path(fp).stem if split_name == "all" else f"{split_name}/{Path(fp).stem}"
            img = _resolve_image(base, fp, tf)
            if img is None:
                skipped.append(SkippedFrame(name, f"image {fp} is missing", SKIP_MISSING))
                continue
            key = img.resolve()
            if key in seen:  # the same photograph twice: it could land in both the training and the held-out set
                skipped.append(
                    SkippedFrame(name, f"image {fp} is listed again (first as {seen[key]})", SKIP_DUPLICATE_FRAME)
                )
                continue
            seen[key] = name
            if not accept_pose(m, tf, name, skipped):
                continue
            where = f"frame {fp}"
            size = _size(fr, top, tf, where)
            if size is None:
                if img.parent not in size_cache:
                    size_cache[img.parent] = _image_size(img)
                size = size_cache[img.parent]
            fx, fy, cx, cy, dist = _intrinsics(fr, top, size, tf, where)
            cam = checked_camera(size, fx, fy, cx, cy, opengl_to_opencv(m), dist, tf, where)
            depth = fr.get("depth_file_path")
            mask = fr.get("mask_path")
            ffiles = FrameFiles(
                color=img,
                depth=inside(base, depth, tf, "depth") if depth else None,
                mask=inside(base, mask, tf, "mask") if mask else None,
                pose=tf,
            )
            records.append(
                FrameRecord(
                    name,
                    cam,
                    ffiles,
                    depth is not None,
                    ImageFrameSource(DepthEncoding.MILLIMETRES, alpha_as_mask=True),
                )
            )
            splits.append(split_name)
    meta = {
        "transforms_files": [str(f) for _, f in files],
        "splits": splits,
        "source_convention": "camera-to-world in OpenGL axes, corner-origin principal point (converted)",
    }
    if any(r.has_depth for r in records):
        meta["depth_units"] = DEPTH_CONVENTION + " (stored as uint16 millimetres)"
    return finish_scene(root, "nerf", records, load_image_frame, skipped, meta)


def read_cameras(path: Path) -> list[tuple[str, Camera]]:
    """The cameras of a ``transforms.json`` without reading any image:
    ``(file_path, camera)`` pairs, converted like :func:`read`. Every frame
    (or the top level) must give ``w`` and ``h``."""
    path = Path(path)
    top = _load_json(path)
    out = []
    for i, fr in enumerate(top["frames"]):
        fp, m = _frame(fr, i, path)
        where = f"frame {fp}"
        size = _size(fr, top, path, where)
        if size is None:
            raise InputError(path, f"{where} has no image size (w, h)", "give w and h at the top level or per frame")
        require_valid_pose(m, path)
        fx, fy, cx, cy, dist = _intrinsics(fr, top, size, path, where)
        out.append((fp, checked_camera(size, fx, fy, cx, cy, opengl_to_opencv(m), dist, path, where)))
    return out


def camera_to_json(cam: Camera) -> dict:
    """One camera's entries in the nerfstudio form (OpenGL axes, corner-origin)."""
    d = {
        "w": cam.width,
        "h": cam.height,
        "fl_x": cam.fx,
        "fl_y": cam.fy,
        "cx": cam.cx + 0.5,
        "cy": cam.cy + 0.5,
        "transform_matrix": opencv_to_opengl(cam.c2w).tolist(),
    }
    if cam.distortion is not None:
        d.update(dict(zip(("k1", "k2", "p1", "p2", "k3"), cam.distortion.as_array().tolist())))
        d["camera_model"] = "OPENCV"
    return d


def write_transforms(
    path: Path, cameras: Sequence[Camera], file_paths: Sequence[str], extra: Sequence[dict] | None = None
) -> None:
    """Write cameras as a nerfstudio-style ``transforms.json`` (per-frame intrinsics)."""
    frames = []
    for i, (cam, fp) in enumerate(zip(cameras, file_paths)):
        fr = {"file_path": fp, **camera_to_json(cam)}
        if extra is not None:
            fr.update(extra[i])
        frames.append(fr)
    write_text_atomic(path, json.dumps({"frames": frames}, indent=1))
