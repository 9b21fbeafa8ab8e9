"""Export a fitted scene (or a whole dataset) for inspection: points, mesh, background, views, turntable, report.

    python apps/export.py SCENE_FILE --out DIR [--what points,mesh,background,views,turntable,report]
                          [--labels labels.npz] [--predictions prediction.npz] [--classification predictions.json]
    python apps/export.py --dataset DATASET --out DIR

Needs no display: views are drawn by Open3D's offscreen renderer (Mesa's
software Vulkan on a machine without a GPU; RaycastingScene images where it
cannot start). DIR/index.html opens from disk with no server or network.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from perfception.cli import ConfigOptions, run_app
from perfception.errors import InputError
from perfception.export import ExportConfig, export_dataset, export_scene
from perfception.run.folder import resolve

EXPORT = ConfigOptions(ExportConfig, title="export options")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene_file", nargs="?", help="scene.npz (or a scene folder holding one)")
    ap.add_argument(
        "--dataset",
        help="a dataset folder of apps/build_dataset.py or a released PeRFception dataset, instead of one scene",
    )
    ap.add_argument(
        "--scannet",
        default=None,
        metavar="ROOT",
        help="--dataset of PeRFception-ScanNet: the ScanNet folder whose label meshes label its scenes",
    )
    ap.add_argument(
        "--cache",
        default=None,
        metavar="DIR",
        help="where a released dataset's scenes are converted (default: $PERFCEPTION_CACHE or ~/.cache/perfception)",
    )
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--labels", help="labels.npz of apps/segment.py label (default: the one beside the scene file)")
    ap.add_argument("--predictions", help="prediction.npz of apps/segment.py predict")
    ap.add_argument("--classification", help="predictions JSON of apps/classify.py predict")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    EXPORT.add_to(ap, ExportConfig())
    args = ap.parse_args(argv)
    config = EXPORT.build(args, ExportConfig())
    if (args.dataset is None) == (args.scene_file is None):
        raise InputError(None, "give a scene file or --dataset, not both or neither", "see apps/export.py --help")
    if args.dataset:
        page = export_dataset(Path(args.dataset), Path(args.out), config, not args.quiet, args.scannet, args.cache)
        print(f"wrote {page} and a report per scene under {Path(args.out) / 'scenes'}/")
        return 0
    scene = Path(args.scene_file)
    scene = scene / "scene.npz" if scene.is_dir() else scene
    if not scene.is_file():
        raise InputError(scene, "no scene file here", "pass scene.npz written by apps/fit.py")
    labels = args.labels or (scene.with_name("labels.npz") if scene.with_name("labels.npz").is_file() else None)
    res = export_scene(scene, Path(args.out), config, labels, args.predictions, args.classification, not args.quiet)
    out = resolve(args.out)
    for what, files in res.files.items():
        shown = ", ".join(str(f.relative_to(out)) for f in files[:4]) + (
            f", ... ({len(files)} files)" if len(files) > 4 else ""
        )
        print(f"{what}: {shown or 'nothing'}")
    for n in res.notes:
        print(n)
    print(f"wrote {args.out}/" + (f"; open {Path(args.out) / 'index.html'}" if "report" in res.files else ""))
    return 0


if __name__ == "__main__":
    run_app(main)
