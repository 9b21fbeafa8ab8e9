"""Write synthetic worlds in the layouts the readers understand.

Every writer renders with :class:`~.raycast.Raycaster`, writes into a
temporary sibling folder and renames it into place, so an interrupted run
never leaves a half-written scene behind.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ...io import to_uint8, write_image
from ...run.folder import atomic_folder
from ..camera import Camera
from ..classes import nyu40_to_scannet20, palette_colors
from ..ply import write_labelled_ply
from ..readers import co3d as co3d_format
from ..readers import sens as sens_format
from ..readers.common import DepthEncoding
from ..readers.nerf import write_transforms
from .objects import ObjectConfig, make_object_world, sphere_cameras
from .raycast import Raycaster, View
from .room import RoomConfig, make_room, room_trajectory
from .world import World


def _write_matrix(path: Path, m: np.ndarray) -> None:
    np.savetxt(path, m, fmt="%.9f")


def render_views(
    world: World, cameras: Sequence[Camera], supersample: int = 2, background=(0, 0, 0), exclude_from_coverage=()
) -> list[View]:
    caster = Raycaster(world)
    return [caster.render(c, supersample, background, exclude_from_coverage) for c in cameras]


def write_labelled_meshes(folder: Path, scene_name: str, world: World) -> None:
    """``<scene>_vh_clean_2.labels.ply`` (ScanNet palette colours, NYU40 labels)
    and ``<scene>_vh_clean_2.ply`` (surface colours), like ScanNet's."""
    mesh = world.mesh
    vlabels = world.object_labels[world.vertex_object]
    colors = palette_colors(nyu40_to_scannet20(vlabels))
    write_labelled_ply(folder / f"{scene_name}_vh_clean_2.labels.ply", mesh.vertices, colors, vlabels, mesh.triangles)
    write_labelled_ply(
        folder / f"{scene_name}_vh_clean_2.ply", mesh.vertices, world.vertex_colors(), vlabels, mesh.triangles
    )


def write_scannet_export(
    out: Path,
    world: World,
    cameras: Sequence[Camera],
    scene_name: str = "scene0000_00",
    color_ext: str = ".png",
    supersample: int = 2,
    meta: dict | None = None,
) -> Path:
    """Render ``cameras`` and write a ScanNet export folder (see
    :mod:`~perfception.geometry.readers.scannet`) plus the labelled meshes
    and ``scene_meta.json``. Depth is uint16 millimetres; 2D labels in
    ``label-filt/`` are NYU40 ids."""
    views = render_views(world, cameras, supersample)
    with atomic_folder(out, "make-synthetic") as tmp:
        for d in ("color", "depth", "pose", "intrinsic", "label-filt"):
            (tmp / d).mkdir()
        K = np.eye(4)
        K[:3, :3] = cameras[0].K
        for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
            _write_matrix(tmp / "intrinsic" / name, K)
        for name in ("extrinsic_color.txt", "extrinsic_depth.txt"):
            _write_matrix(tmp / "intrinsic" / name, np.eye(4))
        for i, (cam, v) in enumerate(zip(cameras, views)):
            write_image(tmp / "color" / f"{i}{color_ext}", v.color)
            write_image(tmp / "depth" / f"{i}.png", DepthEncoding.MILLIMETRES.encode(v.depth))
            write_image(tmp / "label-filt" / f"{i}.png", v.labels.astype(np.uint16))
            _write_matrix(tmp / "pose" / f"{i}.txt", cam.c2w)
        write_labelled_meshes(tmp, scene_name, world)
        info = {
            "generator": "perfception.geometry.synthetic",
            "scene_name": scene_name,
            "frames": len(cameras),
            "image_size": [cameras[0].width, cameras[0].height],
            "objects": [{"name": o.name, "nyu40": o.nyu40} for o in world.objects],
            "depth": "uint16 PNG, millimetres",
            "pose": "camera-to-world, OpenCV axes, metres, z up",
            **(meta or {}),
        }
        (tmp / "scene_meta.json").write_text(json.dumps(info, indent=1))
    return Path(out)


def generate_room(
    out: Path,
    config: RoomConfig = RoomConfig(),
    frames: int = 40,
    width: int = 160,
    height: int = 120,
    color_ext: str = ".png",
    supersample: int = 2,
) -> Path:
    """Make a room (:func:`~.room.make_room`), an outward-looking camera path
    and write it all as a ScanNet export folder. Deterministic for a seed."""
    world = make_room(config)
    cams = room_trajectory(world, frames, width, height, seed=config.seed)
    meta = {"room_config": asdict(config)}
    return write_scannet_export(out, world, cams, f"scene{config.seed:04d}_00", color_ext, supersample, meta)


def write_nerf_scene(
    out: Path,
    world: World,
    cameras: Sequence[Camera],
    split_every: int = 0,
    with_depth: bool = True,
    supersample: int = 2,
    exclude_from_alpha=(),
) -> Path:
    """Write RGBA renders (alpha = coverage of objects not excluded) and a
    nerfstudio-style ``transforms.json`` (OpenGL axes), with depth PNGs in
    millimetres when ``with_depth``. ``split_every`` > 0 writes
    ``transforms_train.json`` / ``transforms_test.json`` instead, every
    ``split_every``-th view in the test split."""
    views = render_views(world, cameras, supersample, exclude_from_coverage=exclude_from_alpha)
    with atomic_folder(out, "make-synthetic") as tmp:
        (tmp / "images").mkdir()
        if with_depth:
            (tmp / "depth").mkdir()
        paths, extras = [], []
        for i, v in enumerate(views):
            rgba = np.concatenate([v.color, to_uint8(v.coverage)[..., None]], axis=2)
            write_image(tmp / "images" / f"r_{i}.png", rgba)
            paths.append(f"./images/r_{i}")
            extra = {}
            if with_depth:
                write_image(tmp / "depth" / f"r_{i}.png", DepthEncoding.MILLIMETRES.encode(v.depth))
                extra["depth_file_path"] = f"depth/r_{i}.png"
            extras.append(extra)
        if split_every > 0:
            test = [i for i in range(len(cameras)) if i % split_every == 0]
            train = [i for i in range(len(cameras)) if i % split_every != 0]
            for name, idx in (("train", train), ("test", test)):
                write_transforms(
                    tmp / f"transforms_{name}.json",
                    [cameras[i] for i in idx],
                    [paths[i] for i in idx],
                    [extras[i] for i in idx],
                )
        else:
            write_transforms(tmp / "transforms.json", cameras, paths, extras)
    return Path(out)


def generate_object(
    out: Path,
    config: ObjectConfig = ObjectConfig(),
    views: int = 40,
    width: int = 100,
    height: int = 100,
    supersample: int = 2,
    distance: float = 4.0,
) -> Path:
    """An object-centric scene in the NeRF layout (cameras on a sphere of
    radius ``distance`` around the object)."""
    world = make_object_world(config)
    cams = sphere_cameras(views, width, height, radius=distance, upper_only=config.ground, seed=config.seed)
    if config.environment:  # opaque images: every pixel shows a surface
        return write_nerf_scene(out, world, cams, supersample=supersample)
    ground = [i for i, o in enumerate(world.objects) if o.name == "ground"]
    return write_nerf_scene(out, world, cams, supersample=supersample, exclude_from_alpha=tuple(ground))


def write_co3d_sequence(
    dataset_root: Path,
    category: str,
    sequence: str,
    cameras: Sequence[Camera],
    views: Sequence[View],
    fmt: str = "ndc_norm_image_bounds",
    depth_scale: float = 1.0,
) -> Path:
    """Write views as a CO3D sequence (images, masks, float16 depth PNGs and
    ``frame_annotations.jgz``) under ``dataset_root/category/sequence``."""
    cat = Path(dataset_root) / category
    seq = cat / sequence
    for d in ("images", "masks", "depths"):
        (seq / d).mkdir(parents=True, exist_ok=True)
    anns = []
    for i, (cam, v) in enumerate(zip(cameras, views)):
        rel = f"{category}/{sequence}"
        write_image(seq / "images" / f"frame{i:06d}.jpg", v.color)
        write_image(seq / "masks" / f"frame{i:06d}.png", to_uint8(v.coverage))
        co3d_format.encode_depth_png(v.depth, seq / "depths" / f"frame{i:06d}.jpg.geometric.png", depth_scale)
        anns.append(
            co3d_format.annotation_for(
                cam,
                sequence,
                i,
                f"{rel}/images/frame{i:06d}.jpg",
                fmt,
                depth_rel=f"{rel}/depths/frame{i:06d}.jpg.geometric.png",
                depth_scale=depth_scale,
                mask_rel=f"{rel}/masks/frame{i:06d}.png",
            )
        )
    path = cat / co3d_format.ANNOTATIONS
    previous = (
        [a for a in co3d_format.load_annotations(path) if a.get("sequence_name") != sequence] if path.is_file() else []
    )
    co3d_format.write_annotations(path, previous + anns)
    return seq


def write_sens_file(path: Path, cameras: Sequence[Camera], views: Sequence[View], color_format: str = "png") -> Path:
    """Write views as a ScanNet ``.sens`` file (colour and depth at the camera's size)."""
    sens_format.write(
        path,
        [v.color for v in views],
        [v.depth for v in views],
        [c.c2w for c in cameras],
        cameras[0].K,
        cameras[0].K,
        color_format=color_format,
    )
    return Path(path)
