#!/usr/bin/env python3
"""Print what a capture folder holds: format, frames, resolution,
intrinsics, depth statistics, skipped frames and the pose convention.

    python apps/scene_info.py PATH [--json] [--depth-encoding mm|sun3d]
"""

from __future__ import annotations

import argparse
import json

from perfception.cli import parse_intrinsics, run_app
from perfception.geometry.readers import open_scene
from perfception.geometry.summary import format_summary, summarize


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("path", help="scene folder (or .sens / transforms*.json file)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--depth-encoding", default="mm", help="7-Scenes-style folders: mm (default) or sun3d")
    ap.add_argument("--color-intrinsics", default=None, help="7-Scenes-style folders: colour camera fx,fy,cx,cy")
    ap.add_argument("--split", default=None, help="NeRF: read only transforms_<split>.json")
    ap.add_argument("--sequence", default=None, help="CO3D: sequence name when PATH is a category folder")
    ap.add_argument("--depth-samples", type=int, default=8, help="frames read for depth statistics")
    args = ap.parse_args(argv)
    scene = open_scene(
        args.path,
        depth_encoding=args.depth_encoding,
        split=args.split,
        sequence=args.sequence,
        color_intrinsics=parse_intrinsics(args.color_intrinsics),
    )
    summary = summarize(scene, args.depth_samples)
    if args.json:
        print(json.dumps(summary.to_json(), indent=1))
    else:
        print(format_summary(summary))
    return 0


if __name__ == "__main__":
    run_app(main)
