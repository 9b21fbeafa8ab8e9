"""The README's first command: the whole pipeline on the embedded samples.

    python apps/demo.py --out outputs/demo [--quick] [--quiet]

1. A generated room (ScanNet layout, exact depth and NYU40-labelled mesh):
   init from depth -> Plenoxel fit -> voxel labels -> a Res16UNet14A trained
   briefly -> per-voxel predictions (a PLY coloured with the ScanNet palette).
2. The bundled label-fusion RGB-D frames (real sensor data, SUN3D depth):
   init from depth -> Plenoxel fit -> held-out renders and metrics.

Everything lands under --out; the last lines say where. About 12 minutes
on 2 CPU cores, most of it the segmentation training's 150 steps (fewer
leave the network near chance on the room: 40 steps scored 7.7 % mIoU
against 56.9 % for 150); --quick: smaller everything. Each stage shows its
progress (--quiet: only the results).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from perfception.cli import run_app
from perfception.dataset.labels import label_scene_file
from perfception.geometry.classes import palette_colors
from perfception.geometry.depth_init import InitConfig, config_to_json, run_init, write_outputs
from perfception.geometry.ply import write_ply
from perfception.geometry.readers import open_scene
from perfception.geometry.synthetic import RoomConfig, generate_room
from perfception.io import write_json_atomic
from perfception.learn.augment import SEGMENTATION_AUGMENT
from perfception.learn.segmentation.data import scene_from_fit
from perfception.learn.segmentation.train import SegmentConfig, evaluate, predict, train_run
from perfception.radiance.presets import preset
from perfception.radiance.train.fit_job import run_fit
from perfception.run.folder import atomic_folder, claim, resolve

#: the repository (this file is perfception/apps/demo.py in it)
REPO = Path(__file__).resolve().parents[2]
#: the bundled label-fusion frames (MIT), beside the package in the repository
LABELFUSION = REPO / "samples" / "labelfusion"


def room_pipeline(out: Path, quick: bool, log, progress: bool = True) -> dict:
    res = 64 if quick else 96
    scan = generate_room(
        out / "scan",
        RoomConfig(seed=7, furniture=6),
        frames=24 if quick else 36,
        width=96 if quick else 128,
        height=72 if quick else 96,
    )
    log(f"room: generated {scan}")
    scene = open_scene(scan)
    init_cfg = InitConfig(image_size=None, grid_resolution=res)
    init = run_init(scene, init_cfg, show_progress=progress)
    write_outputs(out / "init", init, config_to_json(init_cfg, scene))
    log(f"room: init from depth, {init.summary['occupied_voxels']} voxels occupied")
    fit_cfg = preset("quick", resolution=res, steps=300 if quick else 1000, holdout="every:6")
    fit = run_fit(scene, out / "fit", fit_cfg, init_grid=out / "init" / "grid.npz", show_progress=progress)
    log(f"room: fitted, held-out PSNR {fit.metrics['psnr_mean']:.2f} dB")
    labels = label_scene_file(out / "fit" / "scene.npz", next(scan.glob("*_vh_clean_2.labels.ply")))
    log(f"room: {labels.labels.share_labelled * 100:.0f}% of voxels labelled")
    train_cfg = SegmentConfig(
        model="Res16UNet14A", features="SH+D", augment=replace(SEGMENTATION_AUGMENT, dropout=0.0, crop=1.0)
    ).with_options(steps=40 if quick else 150, batch_size=1, lr=0.02)
    voxels = scene_from_fit(out / "fit")
    trainer = train_run(out / "run", train_cfg, [voxels], show_progress=progress)
    metrics = evaluate(trainer.model.eval(), train_cfg, [voxels])
    metrics["split"] = "train (the demo's one room: no held-out scene to score)"
    write_json_atomic(out / "run" / "metrics.json", metrics)
    pred, prob = predict(trainer.model, train_cfg, voxels)
    claim(out / "prediction", "demo")
    write_ply(
        out / "prediction" / "prediction.ply",
        voxels.centers,
        palette_colors(pred),
        {"label": pred.astype(np.uint16), "confidence": prob.max(1).astype(np.float32)},
    )
    log(
        f"room: Res16UNet14A trained {trainer.step} steps ({trainer.seconds:.0f} s), mIoU on this room "
        f"{metrics['miou'] * 100:.1f}% (a fit, not a held-out score)"
    )
    return {
        "psnr_mean": fit.metrics["psnr_mean"],
        "share_labelled": labels.labels.share_labelled,
        "train_miou": metrics["miou"],
        "train_macc": metrics["macc"],
    }


def labelfusion_pipeline(out: Path, quick: bool, log, progress: bool = True) -> dict:
    scene = open_scene(LABELFUSION, depth_encoding="sun3d")
    init_cfg = InitConfig(
        image_size=(320, 240), grid_resolution=96 if quick else 128, min_depth=0.3, max_depth=1.0, min_frames=5
    )
    init = run_init(scene, init_cfg, show_progress=progress)
    write_outputs(out / "init", init, config_to_json(init_cfg, scene))
    log(
        f"label-fusion: init from depth, {init.summary['points_kept']} 5 cm voxels kept, "
        f"{init.summary['points_removed']} outliers removed"
    )
    fit_cfg = preset(
        "quick",
        resolution=init_cfg.grid_resolution,
        steps=400 if quick else 1500,
        image_size=(320, 240),
        holdout="every:5",
        background={"layers": 16, "resolution": 64},
    )
    fit = run_fit(scene, out / "fit", fit_cfg, init_grid=out / "init" / "grid.npz", show_progress=progress)
    # The sensor gives depth on ~28 % of the pixels: the shelf frame (nearer
    # than its 0.3 m range) lies outside the depth-initialised grid; the
    # background model (16 shells around the grid) paints what the grid does not hold.
    log(
        f"label-fusion: fitted with the background model, held-out PSNR {fit.metrics['psnr_mean']:.2f} dB over "
        f"{fit.metrics['test_views']} views ({fit.metrics['train_views']} training views; what has no depth, like the "
        "shelf frame, is outside the grid and left to the background model)"
    )
    return {
        "psnr_mean": fit.metrics["psnr_mean"],
        "ssim_mean": fit.metrics["ssim_mean"],
        "num_voxels": fit.metrics["num_voxels"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="outputs/demo", help="output folder")
    ap.add_argument("--quick", action="store_true", help="smaller and faster")
    ap.add_argument("--quiet", action="store_true", help="no progress lines, only each stage's result")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    log = lambda msg: print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)
    # the whole demo folder is built beside its place and renamed in: a re-run replaces
    # an earlier demo (ours) at once, and an interrupted one leaves the earlier as it was
    with atomic_folder(args.out, "demo") as out:
        report = {
            "room": room_pipeline(out / "room", args.quick, log, not args.quiet),
            "labelfusion": labelfusion_pipeline(out / "labelfusion", args.quick, log, not args.quiet),
        }
        report["seconds"] = time.perf_counter() - t0
        write_json_atomic(out / "demo.json", report)
    out = resolve(args.out)
    print(f"\ndone in {report['seconds']:.0f} s. Outputs in {out}:")
    for line in (
        "room/scan/                        the generated scan (ScanNet layout, labelled mesh *_vh_clean_2.labels.ply)",
        "room/init/init.ply, removed.ply   depth points kept / removed as outliers",
        "room/fit/scene.npz                the fitted Plenoxel scene; renders/ has render | truth | error strips",
        "room/run/model.pt, metrics.json   the segmentation network and its scores",
        "room/prediction/prediction.ply    per-voxel classes (open it in MeshLab, CloudCompare or Open3D)",
        "labelfusion/init/, fit/           the same for the real label-fusion frames (fit/renders/*.png)",
        "demo.json                         the numbers above",
    ):
        print("  " + line)
    return 0


if __name__ == "__main__":
    run_app(main)
