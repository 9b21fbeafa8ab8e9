#!/usr/bin/env python3
"""Fit a Plenoxel radiance field to a capture and save a self-contained scene file.

    python apps/fit.py SCENE --out DIR [--init DIR/grid.npz] [--preset quick|scannet|co3d] [options]

Writes DIR/scene.npz, DIR/metrics.json, DIR/config.json and DIR/renders/
(render | ground truth | error strips of the held-out views). A run that
is killed can be continued with --resume (checkpoints every
--checkpoint-every steps).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from perfception.cli import parse_intrinsics, parse_size, run_app
from perfception.geometry.readers import open_scene
from perfception.radiance.config import PRESETS, preset
from perfception.radiance.fit_job import run_fit


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="a capture folder (any format the readers understand)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--init", default=None, help="grid.npz from apps/init_from_depth.py (initialise from depth)")
    ap.add_argument("--preset", default="quick", choices=sorted(PRESETS), help="starting values (default quick)")
    ap.add_argument("--steps", type=int, help="total steps (the preset's schedule is rescaled)")
    ap.add_argument("--resolution", type=int, help="initial grid resolution")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--image-size", default=None, help="WIDTHxHEIGHT frames are resized to (or 'native')")
    ap.add_argument("--holdout", default=None, help="every:N, evenly:N or split (held-out test views)")
    ap.add_argument("--background", default=None, help="training background: white, black, gray, random")
    ap.add_argument("--eval-background", default=None, help="background of test renders")
    ap.add_argument("--init-mode", default=None, choices=["auto", "grid", "dense"])
    ap.add_argument("--checkpoint-every", type=int)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--backend", default=None, choices=["auto", "kernel", "torch"])
    ap.add_argument("--device", default=None, help="cpu (default) or cuda")
    ap.add_argument("--density-dtype", default=None, choices=["float32", "float16"])
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--depth-encoding", default="mm", help="7-Scenes-style folders: mm or sun3d")
    ap.add_argument(
        "--color-intrinsics",
        default=None,
        help="7-Scenes-style folders: colour camera fx,fy,cx,cy when it differs from the depth camera (7-Scenes: 525,525,320,240)",
    )
    ap.add_argument("--split", default=None, help="NeRF: read only transforms_<split>.json")
    ap.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    ap.add_argument("--keep-checkpoint", action="store_true")
    ap.add_argument("--lpips-weights", default=None, help="local LPIPS (AlexNet) weights file, to report LPIPS")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    overrides = dict(
        steps=args.steps,
        resolution=args.resolution,
        batch_size=args.batch_size,
        holdout=args.holdout,
        background=args.background,
        eval_background=args.eval_background,
        init=args.init_mode,
        checkpoint_every=args.checkpoint_every,
        seed=args.seed,
        backend=args.backend,
        device=args.device,
        density_dtype=args.density_dtype,
        max_frames=args.max_frames,
    )
    if args.image_size is not None:
        overrides["image_size"] = parse_size(args.image_size)
    config = preset(args.preset, **overrides)
    if args.image_size is not None and overrides["image_size"] is None:
        from dataclasses import replace

        config = replace(config, image_size=None)
    lpips_fn = None
    if args.lpips_weights:
        from perfception.radiance.lpips import load_lpips

        lpips_fn = load_lpips(args.lpips_weights)
    scene = open_scene(
        args.scene,
        depth_encoding=args.depth_encoding,
        split=args.split,
        color_intrinsics=parse_intrinsics(args.color_intrinsics),
    )
    result = run_fit(
        scene,
        Path(args.out),
        config,
        Path(args.init) if args.init else None,
        args.resume,
        not args.quiet,
        args.keep_checkpoint,
        lpips_fn,
    )
    m = result.metrics
    if result.already_complete:
        print(f"the fit in {args.out} is already complete ({m.get('steps')} steps): nothing to do")
    if m.get("psnr_mean") is not None:
        print(
            f"held-out PSNR {m['psnr_mean']:.2f} dB, SSIM {m['ssim_mean']:.3f} over {m['test_views']} views (quantisation cost {m['quantization_loss_db']:.3f} dB)"
        )
    print(
        f"{m['steps']} steps in {m['train_seconds']:.1f} s ({m['backend']} backend, {m['samples_per_second'] / 1e6:.1f} M samples/s); {m['num_voxels']} voxels at {m['resolution']}^3; scene file {m['file_bytes'] / 1e6:.2f} MB"
    )
    print(f"wrote {args.out}/: scene.npz metrics.json config.json renders/")
    return 0


if __name__ == "__main__":
    run_app(main)
