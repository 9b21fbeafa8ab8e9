#!/usr/bin/env python3
"""Fit quality on the real samples: the 7-Scenes kitchen and the lego.

    python bench/fit_quality.py [--json] [--only kitchen|lego]

Kitchen: 100 frames at 320x240, every 10th held out, initialised from depth
(apps/init_from_depth.py's stage at a 128^3 grid), 128^3 Plenoxel, 6,000
steps. 7-Scenes ships only its depth camera's intrinsics (585 px); the Kinect
v1 colour camera is ~525 px, so colour is resampled onto the depth camera
with fx = fy = 525 (--color-intrinsics); with 585 for both the held-out PSNR
is ~2 dB lower (blur from a 10 % scale mismatch).

Lego: the 100 training renders at 200x200 on white, every 10th held out,
dense 64^3 start upsampled to 128^3 at step 800, 2,000 steps.

Each is timed end to end (reading, init, fit, evaluation); goals: kitchen
>= 20 dB and lego >= 27 dB mean held-out PSNR, each within 10 minutes on 2
CPU cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from _common import KITCHEN, LEGO, emit, require

from perfception.geometry.depth_init import InitConfig, run_init
from perfception.geometry.readers import open_scene
from perfception.radiance.config import preset
from perfception.radiance.fit_job import run_fit

KITCHEN_COLOR_K = (525.0, 525.0, 320.0, 240.0)


def kitchen(work: Path) -> dict:
    t = time.perf_counter()
    scene = open_scene(require(KITCHEN, "the 7-Scenes kitchen sample"), color_intrinsics=KITCHEN_COLOR_K)
    init = run_init(scene, InitConfig(image_size=(320, 240), grid_resolution=128), show_progress=False)
    init.grid.save(work / "grid.npz")
    cfg = preset("quick", resolution=128, steps=6000, image_size=(320, 240), holdout="every:10", background="black", eval_background="black")
    res = run_fit(scene, work / "kitchen", cfg, work / "grid.npz", show_progress=False)
    return summary(res.metrics, time.perf_counter() - t)


def lego(work: Path) -> dict:
    t = time.perf_counter()
    scene = open_scene(require(LEGO, "the NeRF-synthetic lego sample"))
    cfg = preset(
        "quick", resolution=64, steps=2000, image_size=(200, 200), holdout="every:10", background="white", eval_background="white",
        init="dense", upsample_steps=(800,), upsample_threshold=5.0,
    )
    res = run_fit(scene, work / "lego", cfg, show_progress=False)
    return summary(res.metrics, time.perf_counter() - t)


def summary(m: dict, seconds: float) -> dict:
    return {
        "psnr_mean": m["psnr_mean"], "ssim_mean": m["ssim_mean"], "seconds": seconds, "train_seconds": m["train_seconds"],
        "num_voxels": m["num_voxels"], "file_bytes": m["file_bytes"], "test_views": m["test_views"], "steps": m["steps"],
        "quantization_loss_db": m["quantization_loss_db"], "share_above_20_db": m["share_above_20_db"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", choices=["kitchen", "lego"])
    args = ap.parse_args()
    torch.set_num_threads(torch.get_num_threads())
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, fn in (("kitchen", kitchen), ("lego", lego)):
            if args.only in (None, name):
                result[name] = fn(Path(tmp))
    lines = []
    for name, r in result.items():
        lines.append(
            f"{name:8} PSNR {r['psnr_mean']:.2f} dB  SSIM {r['ssim_mean']:.3f}  {r['seconds']:.0f} s total ({r['train_seconds']:.0f} s training, {r['steps']} steps)  "
            f"{r['num_voxels']} voxels  {r['file_bytes'] / 1e6:.2f} MB  quantisation {r['quantization_loss_db']:+.3f} dB"
        )
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
