"""Rendering a scene file from any set of cameras into separable layers,
and the background augmentation that recombines them.

Layers per camera (``RenderConfig.layers``):

* ``rgb``: the composite, PNG;
* ``fg``: the foreground grid alone as RGBA PNG (colour un-premultiplied,
  alpha = 1 - the grid's leftover transmittance);
* ``bg``: the background alone (the background model, or the constant);
* ``mask``: foreground alpha above 0.1 (the reference's T < 0.9), 0/255 PNG;
* ``depth``: expected z-depth in millimetres, 16-bit PNG (0 where nothing).

Every run also writes the cameras it rendered as ``transforms.json``
(nerfstudio layout: OpenGL camera-to-world, corner-origin intrinsics), so a
render set can be rendered again or fitted. Files land atomically.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ...errors import InputError
from ...geometry.camera import Camera
from ...geometry.readers.nerf import write_transforms
from ...io import check_writes, make_folder, to_uint8, write_image
from ...options import ConfigError, JsonConfig, positive
from ...progress import Progress
from ...run.folder import claim, finish, remove_ours
from ..formats.scene_file import SceneFile
from .metrics import render_camera

LAYERS = ("rgb", "fg", "bg", "mask", "depth")
#: foreground alpha above which a pixel belongs to the mask (T < 0.9)
MASK_ALPHA = 0.1


@dataclass(frozen=True)
class RenderConfig(JsonConfig):
    """How to render a scene file.

    Attributes:
        layers: images written per camera, any of rgb, fg, bg, mask, depth.
        scale: every camera resized by this factor (intrinsics scaled with it).
        background: constant background of a scene without a background model
            (white, black or gray; none: the one the scene was fitted over).
        backend: auto, kernel or torch.
    """

    layers: tuple[str, ...] = ("rgb",)
    scale: float = positive(1.0)
    background: Literal["white", "black", "gray"] | None = None
    backend: Literal["auto", "kernel", "torch"] = "auto"

    def __post_init__(self):
        super().__post_init__()
        unknown = [x for x in self.layers if x not in LAYERS]
        if unknown or not self.layers:
            raise ConfigError(
                "layers", ",".join(self.layers), "unknown or no layers", f"choose from {', '.join(LAYERS)}"
            )


def scene_background(scene: SceneFile, override: str | None = None):
    """What the scene renders over: its background model, or a named constant."""
    if scene.background_model is not None:
        return scene.background_model
    if override is not None:
        return override
    v = float(scene.background.get("color", [0, 0, 0])[0])
    return {1.0: "white", 0.0: "black", 0.5: "gray"}.get(v, "black")


def render_cameras(
    scene: SceneFile,
    cameras: Sequence[Camera],
    names: Sequence[str],
    out: Path,
    config: RenderConfig = RenderConfig(),
    show_progress: bool = True,
    inputs=(),
) -> list[Path]:
    """Render ``cameras`` (OpenCV camera-to-world, the scene's world frame)
    into ``out``: ``<name>.png`` and ``<name>_<layer>.png`` per camera, and
    ``transforms.json``. ``out`` is claimed first (:func:`perfception.run.folder.claim`:
    a folder of someone else's files, a capture's among them, is refused).
    Returns the files written."""
    if len(cameras) != len(names):
        raise ValueError("one name per camera")
    if len(set(names)) != len(names):
        raise InputError(None, "two cameras would write the same file", "give the cameras distinct names")
    _check_render_size(cameras, config.scale)
    out = claim(out, "render", inputs)
    check_writes([out / "transforms.json", *(out / _file_name(n, layer) for n in names for layer in config.layers)])
    remove_ours(out / "transforms.json")  # written last: a killed re-render never lists the last run's cameras
    background = scene_background(scene, config.background)
    cams = [
        c
        if config.scale == 1.0
        else c.scaled(max(1, round(c.width * config.scale)), max(1, round(c.height * config.scale)))
        for c in cameras
    ]
    written: list[Path] = []
    bar = Progress(len(cams), "render", enabled=show_progress)
    for cam, name in zip(cams, names):
        img = render_camera(scene.grid, cam, background, config.backend, scene.near_clip)
        for layer in config.layers:
            path = out / _file_name(name, layer)
            make_folder(path.parent)
            write_image(path, _layer(img, layer, background))
            written.append(path)
        bar.update()
    bar.close()
    rgb_name = "rgb" if "rgb" in config.layers else config.layers[0]
    files = [f"{n}.png" if rgb_name == "rgb" else f"{n}_{rgb_name}.png" for n in names]
    write_transforms(out / "transforms.json", cams, files)
    written.append(out / "transforms.json")
    finish(out)
    return written


#: bytes a render holds per pixel at once: its rays (origins, directions), the
#: marched samples' running sums and the float32 layers (rgb, alpha, depth, background)
RENDER_BYTES_PER_PIXEL = 256
#: the longest image side a render makes (PNG and OpenCV allow more; no screen needs it)
MAX_SIDE = 32768


def _check_render_size(cameras: Sequence[Camera], scale: float) -> None:
    """Refuse a render whose image size (the cameras' sizes times ``scale``)
    exceeds :data:`MAX_SIDE` or the memory here, before anything is made."""
    from ...resources import require_memory

    if not cameras:
        return
    big = max(cameras, key=lambda c: c.width * c.height)
    w, h = round(big.width * scale), round(big.height * scale)
    if max(w, h) > MAX_SIDE:
        raise InputError(
            None,
            f"--scale {scale:g} makes {w:,}x{h:,}-pixel images (at most {MAX_SIDE:,} pixels a side are rendered)",
            f"give a --scale of at most {MAX_SIDE / max(big.width, big.height):.3g}",
        )
    require_memory(
        float(w) * h * RENDER_BYTES_PER_PIXEL,
        f"rendering {w:,}x{h:,}-pixel images (--scale {scale:g})",
        None,
        "give a smaller --scale",
    )


def _file_name(name: str, layer: str) -> str:
    """The file a camera's layer is written to (``name.png`` for rgb, ``name_fg.png``, ...)."""
    return name + ("" if layer == "rgb" else f"_{layer}") + ".png"


def _layer(img, layer: str, background) -> np.ndarray:
    if layer == "rgb":
        return to_uint8(img.rgb)
    if layer == "mask":
        return np.where(img.alpha > MASK_ALPHA, 255, 0).astype(np.uint8)
    if layer == "depth":
        return np.clip(np.round(img.depth * 1000), 0, 65535).astype(np.uint16)
    if layer == "fg":
        fg = img.foreground if img.foreground is not None else _foreground_over_constant(img, background)
        a = img.alpha[..., None]
        colour = np.where(a > 1e-6, fg / np.maximum(a, 1e-6), 0.0)
        return np.concatenate([to_uint8(colour), to_uint8(img.alpha)[..., None]], axis=2)
    if layer == "bg":
        if img.background is not None:
            return to_uint8(img.background)
        from ..config import background_value

        return np.full(img.rgb.shape, to_uint8(np.array(background_value(background))), np.uint8)
    raise ValueError(layer)


def _foreground_over_constant(img, background) -> np.ndarray:
    """The grid's premultiplied colour from a render over a constant: rgb - (1 - alpha) * bg."""
    from ..config import background_value

    return np.clip(img.rgb - (1 - img.alpha[..., None]) * background_value(background), 0, None)
