"""Render a fitted scene file, without the source data.

    python apps/render.py SCENE_FILE --out DIR [--cameras transforms.json | --test-views | --train-views] [--depth]

--cameras takes a nerfstudio/instant-ngp transforms.json (OpenGL camera-to-world,
corner-origin intrinsics, w and h given) in the world frame of the data the
scene was fitted on, and writes one PNG per camera named after its file_path.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from perfception.cli import run_app
from perfception.errors import InputError
from perfception.geometry.readers.nerf import read_cameras
from perfception.radiance.evaluate import render_camera, write_png
from perfception.radiance.scene_file import load_scene


def output_name(file_path: str) -> Path:
    """``./images/r_0`` -> ``images/r_0.png`` (inside the output folder)."""
    p = Path(file_path)
    if p.is_absolute() or ".." in p.parts:
        raise InputError(None, f"camera file_path {file_path!r} leaves the output folder", "use relative file paths")
    parts = [q for q in p.parts if q != "."]
    return Path(*parts).with_suffix(".png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene_file", help="scene.npz written by apps/fit.py")
    ap.add_argument("--out", required=True)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--cameras", help="transforms.json with the cameras to render")
    src.add_argument("--test-views", action="store_true", help="the scene file's held-out cameras (default)")
    src.add_argument("--train-views", action="store_true", help="the scene file's training cameras")
    ap.add_argument("--background", default=None, help="white, black or gray (default: the scene file's)")
    ap.add_argument("--depth", action="store_true", help="also write depth as 16-bit PNG in millimetres")
    ap.add_argument("--backend", default="auto", choices=["auto", "kernel", "torch"])
    args = ap.parse_args(argv)
    scene = load_scene(args.scene_file)
    if args.cameras:
        jobs = [(output_name(fp), cam) for fp, cam in read_cameras(Path(args.cameras))]
    else:
        cams, names = (
            (scene.train_cameras, scene.train_names) if args.train_views else (scene.test_cameras, scene.test_names)
        )
        if not cams:
            raise InputError(args.scene_file, "holds no cameras of that split", "pass --cameras transforms.json")
        prefix = "train" if args.train_views else "test"
        jobs = [(Path(f"{prefix}_{str(n).replace('/', '_')}.png"), c) for n, c in zip(names, cams)]
    bg = args.background
    if bg is None:
        v = float(scene.background.get("color", [0, 0, 0])[0])
        bg = {1.0: "white", 0.0: "black", 0.5: "gray"}.get(v, "black")
    out = Path(args.out)
    for name, cam in jobs:
        img = render_camera(scene.grid, cam, bg, args.backend)
        target = out / name
        target.parent.mkdir(parents=True, exist_ok=True)
        write_png(target, np.clip(np.round(img.rgb * 255), 0, 255).astype(np.uint8))
        if args.depth:
            import cv2

            d = np.clip(np.round(img.depth * 1000), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(target.with_name(target.stem + "_depth.png")), d)
    print(f"rendered {len(jobs)} views into {out}/")
    return 0


if __name__ == "__main__":
    run_app(main)
