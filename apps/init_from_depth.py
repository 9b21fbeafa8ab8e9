#!/usr/bin/env python3
"""RGB-D scan -> clean initial voxel grid for the Plenoxel fitter.

    python apps/init_from_depth.py SCENE --out DIR [options]

Writes DIR/init.ply (kept points), DIR/removed.ply (outliers), DIR/grid.npz
(occupancy the fitter reads), DIR/summary.json and DIR/config.json. Exit
status 2 on bad input, 3 when the scene is defective (too few sharp frames;
summary.json says why).
"""

from __future__ import annotations

import argparse
import sys

from perfception.cli import parse_intrinsics, parse_size, run_app
from perfception.errors import DefectiveSceneError
from perfception.geometry.depth_init import InitConfig, config_to_json, run_init, write_defective, write_outputs
from perfception.geometry.readers import open_scene
from perfception.geometry.tsdf import TsdfConfig


def build_parser() -> argparse.ArgumentParser:
    d = InitConfig()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="any RGB-D scene the readers understand")
    ap.add_argument("--out", required=True, help="output folder (replaced atomically)")
    ap.add_argument("--depth-encoding", default="mm", help="7-Scenes-style folders: mm or sun3d")
    ap.add_argument(
        "--color-intrinsics",
        default=None,
        help="7-Scenes-style folders: colour camera fx,fy,cx,cy when it differs from the depth camera",
    )
    ap.add_argument("--max-frames", type=int, default=d.max_frames)
    ap.add_argument(
        "--blur-threshold",
        type=float,
        default=d.blur_threshold,
        help="variance of Laplacian below which a frame is dropped",
    )
    ap.add_argument("--min-frames", type=int, default=d.min_frames, help="fewer usable frames make the scene defective")
    ap.add_argument("--image-size", default="640x480", help="WIDTHxHEIGHT frames are resized to, or 'native'")
    ap.add_argument("--max-depth", type=float, default=d.max_depth, help="depth truncation (m)")
    ap.add_argument("--min-depth", type=float, default=d.min_depth, help="ignore depth at or below this (m)")
    ap.add_argument("--points-per-frame", type=int, default=d.points_per_frame)
    ap.add_argument("--voxel-size", type=float, default=d.voxel_size, help="outlier-filter voxel size (m)")
    ap.add_argument(
        "--keep-components-min",
        type=int,
        default=d.keep_components_min,
        help="also keep components with at least this many voxels",
    )
    ap.add_argument("--grid-resolution", type=int, default=d.grid_resolution)
    ap.add_argument("--dilate", type=int, default=d.dilate)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--tsdf-check", action="store_true", help="cross-check against an Open3D VoxelBlockGrid TSDF")
    ap.add_argument("--tsdf-voxel", type=float, default=TsdfConfig().voxel_size, help="TSDF voxel size (m)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    config = InitConfig(
        max_frames=args.max_frames,
        blur_threshold=args.blur_threshold,
        min_frames=args.min_frames,
        image_size=parse_size(args.image_size),
        max_depth=args.max_depth,
        min_depth=args.min_depth,
        points_per_frame=args.points_per_frame,
        voxel_size=args.voxel_size,
        keep_components_min=args.keep_components_min,
        grid_resolution=args.grid_resolution,
        dilate=args.dilate,
        seed=args.seed,
        tsdf_check=args.tsdf_check,
        tsdf=TsdfConfig(voxel_size=args.tsdf_voxel),
    )
    scene = open_scene(
        args.scene, depth_encoding=args.depth_encoding, color_intrinsics=parse_intrinsics(args.color_intrinsics)
    )
    cfg_json = {**config_to_json(config, scene), "depth_encoding": args.depth_encoding}
    try:
        result = run_init(scene, config, show_progress=not args.quiet)
    except DefectiveSceneError as e:
        write_defective(args.out, e.summary, cfg_json)
        raise
    write_outputs(args.out, result, cfg_json)
    for w in result.warnings:
        print(w, file=sys.stderr)
    s = result.summary
    print(
        f"{s['frames_used']}/{s['frames_total']} frames used ({s['frames_blurry']} blurry, {s['frames_bad_pose']} bad pose); "
        f"{s['points_kept']} voxels kept, {s['points_removed']} removed in {s['components'] - s['components_kept']} outlier components; "
        f"{s['occupied_voxels']} of {s['grid_resolution']}^3 grid voxels occupied; {s['seconds']:.1f} s"
    )
    if "tsdf_check" in s:
        t = s["tsdf_check"]
        print(
            f"TSDF check: precision {t['precision']:.3f}, recall {t['recall']:.3f} at {t['threshold_m'] * 100:.0f} cm, Chamfer {t['chamfer_m'] * 100:.2f} cm"
        )
    print(f"wrote {args.out}/: init.ply removed.ply grid.npz summary.json config.json")
    return 0


if __name__ == "__main__":
    run_app(main)
