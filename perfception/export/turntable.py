"""Radiance renders along an orbit: PNG frames and an MP4 (OpenCV's
``VideoWriter``, MPEG-4 part 2, which every OpenCV wheel can write)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..geometry.poses import orbit_cameras
from ..io import atomic_path
from ..progress import Progress
from ..radiance.evaluate import render_camera
from ..radiance.render_job import scene_background
from ..radiance.scene_file import SceneFile


def turntable(scene: SceneFile, out: Path, frames: int = 36, longest_side: int = 320, fps: int = 12, show_progress: bool = True) -> list[Path]:  # fmt: skip
    """``frames`` renders on a circle about the scene's up axis through its
    centre (:func:`~perfception.geometry.poses.orbit_cameras`) as
    ``out/frame_XXXX.png`` and ``out/turntable.mp4``. Returns the files."""
    if not scene.train_cameras:
        from ..errors import InputError

        raise InputError(None, "the scene file holds no training cameras to place an orbit by", "refit the scene")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cams = orbit_cameras(scene.train_cameras, scene.grid.normalization.center, frames, longest_side)
    bg = scene_background(scene)
    near = float(scene.config.get("near_clip", 0.0))
    written, images = [], []
    bar = Progress(len(cams), "turntable", enabled=show_progress)
    for i, cam in enumerate(cams):
        rgb = np.round(np.clip(render_camera(scene.grid, cam, bg, "auto", near).rgb, 0, 1) * 255).astype(np.uint8)
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        path = out / f"frame_{i:04d}.png"
        with atomic_path(path) as tmp:
            ok, buf = cv2.imencode(".png", bgr)
            tmp.write_bytes(buf.tobytes())
        written.append(path)
        images.append(bgr)
        bar.update()
    bar.close()
    video = out / "turntable.mp4"
    with atomic_path(video) as tmp:
        tmp_mp4 = tmp.with_name(tmp.name + ".mp4")  # the container is chosen by suffix
        h, w = images[0].shape[:2]
        writer = cv2.VideoWriter(str(tmp_mp4), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise OSError("OpenCV cannot write MP4 here (no mp4v encoder)")
        for img in images:
            writer.write(img)
        writer.release()
        tmp_mp4.replace(tmp)
    written.append(video)
    return written
