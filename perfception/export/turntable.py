"""Radiance renders along an orbit: PNG frames and an MP4 that browsers
play: H.264 (``avc1``, yuv420p, ``faststart`` so playback starts before the
whole file has loaded), encoded by PyAV (FFmpeg's libx264, shipped in its
wheel). OpenCV's writer only has MPEG-4 part 2 (``mp4v``), which no
browser decodes."""

from __future__ import annotations

from pathlib import Path

from ..geometry.poses import cube_ring_cameras, orbit_cameras
from ..io import atomic_path, make_folder, to_uint8, write_image
from ..progress import Progress
from ..radiance.evaluate.metrics import render_camera
from ..radiance.evaluate.render_job import scene_background
from ..radiance.formats.scene_file import SceneFile


def turntable(
    scene: SceneFile, out: Path, frames: int = 36, longest_side: int = 320, fps: int = 12, show_progress: bool = True
) -> list[Path]:
    """``frames`` renders on a circle about the scene's up axis through its
    centre (:func:`~perfception.geometry.poses.orbit_cameras`) as
    ``out/frame_XXXX.png`` and ``out/turntable.mp4``. Returns the files."""
    out = Path(out)
    make_folder(out)
    # a converted scene may come without cameras: a ring about its cube stands in
    around = scene.train_cameras or cube_ring_cameras(scene.grid.normalization)
    cams = orbit_cameras(around, scene.grid.normalization.center, frames, longest_side)
    bg = scene_background(scene)
    near = scene.near_clip
    written, images = [], []
    bar = Progress(len(cams), "turntable", enabled=show_progress)
    for i, cam in enumerate(cams):
        rgb = to_uint8(render_camera(scene.grid, cam, bg, "auto", near).rgb)
        written.append(write_image(out / f"frame_{i:04d}.png", rgb))
        images.append(rgb)
        bar.update()
    bar.close()
    video = out / "turntable.mp4"
    write_video(video, images, fps)
    written.append(video)
    return written


def write_video(path: Path, frames: list, fps: int) -> None:
    """Write RGB uint8 frames (H, W, 3) as an H.264 MP4 (see the module
    docstring); odd sizes are padded to even (yuv420p needs them)."""
    import av
    import numpy as np

    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2
    with atomic_path(path) as tmp:  # faststart rewrites the file by name: a path, not a file object
        with av.open(str(tmp), mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
            stream.options = {"crf": "20", "preset": "medium"}
            for img in frames:
                if (ph, pw) != (h, w):
                    img = np.pad(img, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge")
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
