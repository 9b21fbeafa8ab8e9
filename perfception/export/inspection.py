"""Pictures of a scene's geometry without a display: the voxels coloured by
RGB, label, prediction or error, from the training cameras, an orbit and a
top view, with the capture's camera frusta drawn in.

Open3D's ``OffscreenRenderer`` (filament) draws them; on a machine without
a GPU it runs on Mesa's software Vulkan driver (Debian: ``libvulkan1
mesa-vulkan-drivers``, which ``scripts/setup.sh`` installs). Where it cannot
start, that is said once and the images come from ``o3d.t.geometry.
RaycastingScene`` instead (voxels as cubes, Lambert shading, no frusta).
Cameras are OpenCV camera-to-world (see :mod:`perfception.geometry.camera`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Camera
from ..geometry.conventions import look_at
from ..io import to_uint8
from .geometry import VoxelPoints

_WARNED: dict = {}
BACKGROUND = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class NamedView:
    """A camera to draw from, with the file stem it is saved under."""

    name: str
    camera: Camera


def inspection_cameras(
    points: VoxelPoints, train: Sequence[Camera], size: tuple[int, int] = (320, 240), count: int = 4
) -> list[NamedView]:
    """Up to ``count`` training cameras (evenly chosen), ``count`` cameras on
    an orbit around the voxels and one looking straight down (world +z up
    for object cubes; rooms are ScanNet's z up too)."""
    w, h = size
    views = []
    for k in np.unique(np.linspace(0, len(train) - 1, min(count, len(train))).round().astype(int)) if train else []:
        c = train[int(k)]
        views.append(NamedView(f"train_{int(k):03d}", c.scaled(w, round(w * c.height / c.width))))
    lo, hi = points.xyz.min(0), points.xyz.max(0)
    center, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2) + 1e-6
    fx = 0.5 * w / math.tan(math.radians(25))
    dist = radius / math.sin(math.radians(22))
    for i in range(count):
        a = 2 * math.pi * i / count
        eye = center + dist * np.array([math.cos(a) * math.cos(0.5), math.sin(a) * math.cos(0.5), math.sin(0.5)])
        views.append(NamedView(f"orbit_{i:02d}", Camera(w, h, fx, fx, (w - 1) / 2, (h - 1) / 2, look_at(eye, center))))
    eye = center + np.array([0, 0, dist])
    top = look_at(eye, center, up=np.array([0.0, 1.0, 0.0]))
    views.append(NamedView("top", Camera(w, h, fx, fx, (w - 1) / 2, (h - 1) / 2, top)))
    return views


def render_views(
    points: VoxelPoints, colors: np.ndarray, views: Sequence[NamedView], frusta: Sequence[Camera] = ()
) -> list[np.ndarray]:
    """(H, W, 3) uint8 images of the voxels in ``colors`` (N, 3) uint8 from each view."""
    try:
        return _render_filament(points, colors, views, frusta)
    except RuntimeError as e:
        if "filament" not in _WARNED:
            _WARNED["filament"] = True
            print(
                f"note: Open3D's offscreen renderer cannot start here ({e}); drawing with RaycastingScene instead "
                "(install libvulkan1 and mesa-vulkan-drivers for the filament renderer)",
                file=sys.stderr,
            )
        return [_render_raycast(points, colors, v.camera) for v in views]


def renderer_name() -> str:
    """Which renderer :func:`render_views` uses on this machine."""
    return "raycasting" if _WARNED.get("filament") else "filament"


#: the process's one offscreen renderer and its canvas size: Filament aborts the process
#: (exit 134, "destroying MaterialInstance ... still in use") when a second renderer is
#: made or one is destroyed, so there is one, never released, and every view is drawn
#: into the top-left corner of its canvas (the same intrinsics, cropped)
_RENDERER: dict = {}
#: the smallest canvas: views up to this size share the first renderer
MIN_CANVAS = 640


def _offscreen(w: int, h: int):
    """The renderer, created on first use with a canvas of at least ``w`` x ``h``
    (None when a view is larger than the canvas it was made with)."""
    import open3d as o3d

    if "renderer" not in _RENDERER:
        size = (max(w, MIN_CANVAS), max(h, MIN_CANVAS))
        r = o3d.visualization.rendering.OffscreenRenderer(*size)
        r.scene.view.set_post_processing(False)  # no tone mapping: unlit colours come out as given
        _RENDERER.update(renderer=r, size=size)
    cw, ch = _RENDERER["size"]
    return _RENDERER["renderer"] if w <= cw and h <= ch else None


def _render_filament(points: VoxelPoints, colors, views, frusta) -> list[np.ndarray]:
    import open3d as o3d

    rendering = o3d.visualization.rendering
    out = []
    for v in views:
        cam = v.camera
        r = _offscreen(cam.width, cam.height)
        if r is None:  # larger than the canvas: a renderer of its own would abort the process
            out.append(_render_raycast(points, colors, cam))
            continue
        scene = r.scene
        scene.clear_geometry()
        scene.set_background([*BACKGROUND, 1.0])
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.xyz))
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255)
        mat = rendering.MaterialRecord()
        mat.shader = "defaultUnlit"
        mat.point_size = float(max(2.0, _pixels_per_voxel(points, cam)))
        scene.add_geometry("voxels", pc, mat)
        if frusta and not v.name.startswith("train"):  # a training camera would see its own frustum
            lines = rendering.MaterialRecord()
            lines.shader = "unlitLine"
            lines.line_width = 1.5
            scene.add_geometry("frusta", _frusta(frusta, points), lines)
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
        cw, ch = _RENDERER["size"]
        r.setup_camera(K, np.linalg.inv(cam.c2w), cw, ch)
        out.append(np.asarray(r.render_to_image())[: cam.height, : cam.width, :3].copy())
        scene.clear_geometry()
    return out


def _pixels_per_voxel(points: VoxelPoints, cam: Camera) -> float:
    d = np.median(np.linalg.norm(points.xyz - cam.center, axis=1)) if len(points) else 1.0
    return cam.fx * points.voxel_size / max(d, 1e-6)


def _frusta(cameras: Sequence[Camera], points: VoxelPoints):
    import open3d as o3d

    scale = 0.05 * float(np.linalg.norm(points.xyz.max(0) - points.xyz.min(0))) if len(points) else 0.1
    ls = o3d.geometry.LineSet()
    for c in cameras:
        K = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]])
        f = o3d.geometry.LineSet.create_camera_visualization(c.width, c.height, K, np.linalg.inv(c.c2w), scale)
        ls += f
    ls.paint_uniform_color([0.15, 0.3, 0.9])
    return ls


def _render_raycast(points: VoxelPoints, colors, cam: Camera, max_voxels: int = 300_000) -> np.ndarray:
    import open3d as o3d

    rng = np.random.default_rng(0)
    idx = (
        np.arange(len(points))
        if len(points) <= max_voxels
        else np.sort(rng.choice(len(points), max_voxels, replace=False))
    )
    verts, tris = _cubes(points.xyz[idx], points.voxel_size)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    K = o3d.core.Tensor(np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]]))
    rays = scene.create_rays_pinhole(K, o3d.core.Tensor(np.linalg.inv(cam.c2w)), cam.width, cam.height)
    hit = scene.cast_rays(rays)
    prim = hit["primitive_ids"].numpy()
    normal = hit["primitive_normals"].numpy()
    ok = prim != scene.INVALID_ID
    img = np.ones((cam.height, cam.width, 3)) * np.array(BACKGROUND)
    light = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])
    shade = 0.45 + 0.55 * np.abs(normal[ok] @ light)
    img[ok] = np.asarray(colors)[idx][prim[ok] // 12] / 255 * shade[:, None]
    return to_uint8(img)


def _cubes(centers: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned cubes: (8N, 3) vertices and (12N, 3) triangles, voxel i's at rows 12 i .. 12 i + 11."""
    corner = (np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)]) - 0.5) * size
    faces = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    verts = (centers[:, None, :] + corner[None]).reshape(-1, 3)
    tris = (faces[None] + 8 * np.arange(len(centers))[:, None, None]).reshape(-1, 3)
    return verts, tris
