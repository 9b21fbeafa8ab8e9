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
from pathlib import Path

from perfception.cli import ConfigOptions, run_app
from perfception.errors import DefectiveSceneError
from perfception.geometry.depth_init import InitConfig, config_to_json, run_init, write_defective, write_outputs
from perfception.geometry.readers import SourceConfig, open_source
from perfception.run.folder import check_replaceable

SOURCE = ConfigOptions(SourceConfig, positional=("path",), title="capture")
INIT = ConfigOptions(InitConfig, exclude=("tsdf.max_depth",), title="init options")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    SOURCE.add_to(ap, SourceConfig(Path(".")))
    ap.add_argument("--out", required=True, help="output folder (replaced atomically)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    INIT.add_to(ap, InitConfig())
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    source = SOURCE.build(args, SourceConfig(Path(".")))
    config = INIT.build(args, InitConfig())
    inputs = (source.path,)
    check_replaceable(args.out, "init-from-depth", inputs)  # a refused output is said before the work, not after
    scene = open_source(source)
    cfg_json = {**config_to_json(config, scene), "depth_encoding": source.depth_encoding}
    try:
        result = run_init(scene, config, show_progress=not args.quiet)
    except DefectiveSceneError as e:
        write_defective(args.out, e.summary, cfg_json, inputs)
        raise
    write_outputs(args.out, result, cfg_json, inputs)
    for w in result.warnings:
        print(w, file=sys.stderr)
    s = result.summary
    print(
        f"{s['frames_used']}/{s['frames_total']} frames used ({s['frames_blurry']} blurry, {s['frames_bad_pose']} bad "
        "pose); "
        f"{s['points_kept']} voxels kept, {s['points_removed']} removed in {s['components'] - s['components_kept']} "
        "outlier components; "
        f"{s['occupied_voxels']} of {s['grid_resolution']}^3 grid voxels occupied; {s['seconds']:.1f} s"
    )
    if "tsdf_check" in s:
        t = s["tsdf_check"]
        chamfer = "none" if t["chamfer_m"] is None else f"{t['chamfer_m'] * 100:.2f} cm"
        print(
            f"TSDF check: precision {t['precision']:.3f}, recall {t['recall']:.3f} at {t['threshold_m'] * 100:.0f} "
            f"cm, Chamfer {chamfer}"
        )
    print(f"wrote {args.out}/: init.ply removed.ply grid.npz summary.json config.json")
    return 0


if __name__ == "__main__":
    run_app(main)
