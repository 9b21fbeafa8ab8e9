"""Render a fitted scene file, without the source data, into separable layers.

    python apps/render.py SCENE_FILE --out DIR [--cameras transforms.json | --test-views | --train-views
                          | --random-poses N | --orbit N] [--test-poses recorded|aligned|interpolated]
                          [--layers rgb,fg,bg,mask,depth] [--scale S]

--cameras takes a nerfstudio/instant-ngp transforms.json (OpenGL camera-to-world,
corner-origin intrinsics, w and h given) in the world frame of the data the
scene was fitted on, and writes one PNG per camera named after its file_path.
--random-poses draws PeRFception's random poses between pairs of training
cameras; --orbit circles the scene's up axis. --test-poses picks the held-out
cameras' poses: as recorded (default), or where a fit with --eval-align or
--eval-interpolate scored them. Every run writes the cameras it rendered as
DIR/transforms.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from perfception.cli import ConfigOptions, count_type
from perfception.errors import InputError
from perfception.geometry.poses import RandomPoseConfig, cube_ring_cameras, orbit_cameras, pose_unit, random_poses
from perfception.geometry.readers.nerf import read_cameras
from perfception.radiance.evaluate.render_job import RenderConfig, render_cameras
from perfception.radiance.formats.scene_file import REFINED_POSES, load_scene

RENDER = ConfigOptions(RenderConfig, title="render options")
POSES = ConfigOptions(
    RandomPoseConfig,
    exclude=("count",),
    flags={"longest_side": "--pose-longest-side", "seed": "--pose-seed"},
    title="random poses (--random-poses) and orbits (--orbit)",
)


def output_name(file_path: str) -> str:
    """``./images/r_0`` -> ``images/r_0`` (inside the output folder, no suffix)."""
    p = Path(file_path)
    if p.is_absolute() or ".." in p.parts:
        raise InputError(None, f"camera file_path {file_path!r} leaves the output folder", "use relative file paths")
    parts = [q for q in p.parts if q != "."]
    return str(Path(*parts).with_suffix(""))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene_file", help="scene.npz written by apps/fit.py")
    ap.add_argument("--out", required=True, help="output folder")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--cameras", help="transforms.json with the cameras to render")
    src.add_argument("--test-views", action="store_true", help="the scene file's held-out cameras (default)")
    src.add_argument("--train-views", action="store_true", help="the scene file's training cameras")
    src.add_argument(
        "--random-poses", type=count_type("--random-poses"), metavar="N", help="N random poses between training cameras"
    )
    src.add_argument(
        "--orbit", type=count_type("--orbit"), metavar="N", help="N cameras on a circle around the scene's up axis"
    )
    ap.add_argument(
        "--test-poses",
        choices=("recorded", *REFINED_POSES),
        default="recorded",
        help="the held-out cameras' poses: as recorded, aligned to their photographs (fit --eval-align), or moved "
        "by the training cameras' corrections (fit --eval-interpolate)",
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    RENDER.add_to(ap, RenderConfig())
    POSES.add_to(ap, RandomPoseConfig())
    return ap


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.test_poses != "recorded" and (
        args.cameras or args.train_views or args.random_poses is not None or args.orbit is not None
    ):
        parser.error("--test-poses picks the held-out cameras' poses: give it with --test-views (or alone)")
    config = RENDER.build(args, RenderConfig())
    scene = load_scene(args.scene_file)
    if args.cameras:
        pairs = read_cameras(Path(args.cameras))
        names, cams = [output_name(fp) for fp, _ in pairs], [c for _, c in pairs]
    elif args.random_poses is not None or args.orbit is not None:
        # a converted scene may come without cameras: a ring about its cube stands in
        around = scene.train_cameras or cube_ring_cameras(scene.grid.normalization)
        poses = POSES.build(args, RandomPoseConfig())
        if args.random_poses is not None:
            unit = pose_unit(around, scene.grid.normalization.center)
            cams = random_poses(around, RandomPoseConfig(**{**vars(poses), "count": args.random_poses}), unit)
            names = [f"random_{i:04d}" for i in range(len(cams))]
        else:
            center = scene.grid.normalization.center
            cams = orbit_cameras(around, center, args.orbit, poses.longest_side)
            names = [f"orbit_{i:04d}" for i in range(len(cams))]
    else:
        cams, frame_names = (
            (scene.train_cameras, scene.train_names) if args.train_views else (scene.test_cameras, scene.test_names)
        )
        if not cams:
            raise InputError(args.scene_file, "holds no cameras of that split", "pass --cameras transforms.json")
        prefix = "train" if args.train_views else "test"
        if args.test_poses != "recorded":
            cams = _refined_test_cameras(args.scene_file, scene, args.test_poses)
            prefix = f"test_{args.test_poses}"
        names = [f"{prefix}_{str(n).replace('/', '_')}" for n in frame_names]
    written = render_cameras(
        scene, cams, names, Path(args.out), config, show_progress=not args.quiet, inputs=(args.scene_file, args.cameras)
    )
    layers = ", ".join(config.layers)
    print(f"rendered {len(cams)} cameras ({layers}) into {args.out}/: {len(written)} files, transforms.json")
    return 0


def _refined_test_cameras(path, scene, kind: str) -> list:
    if kind not in scene.refined_test_cameras:
        flag = {"aligned": "--align.eval", "interpolated": "--align.interpolate --align.steps ..."}[kind]
        raise InputError(
            path, f"holds no {kind} test cameras", f"fit the scene with {flag}, or render --test-poses recorded"
        )
    return scene.refined_test_cameras[kind]
