#!/usr/bin/env python3
"""Where a training step's time goes, at full resolution, and what the
step's optimisations buy, measured in the same run.

    python bench/fit_step_profile.py [--json] [--steps N]

The kitchen at 640x480 (90 training views), its depth init at 256^3, the
256^3 Plenoxel of ``bench/fit_quality.py --full``; after 5 warm-up steps,
N steps of the fitter with the time of each phase (``Fitter.phase_seconds``):
``rays`` (sampling the batch, grid space), ``render_backward`` (the fused
kernel's forward + backward), ``tv`` (the TV gradients), ``rows`` (the union
of touched rows), ``rmsprop`` (the fused update of those rows).

Then, on the same grid and the same random rows, each optimisation against
what it replaced (median of 20 calls each):

* TV: the fused C++ loop over density and SH against the PyTorch path
  (``add_tv_grad_`` on each group);
* the touched-row union: a mask over the N voxels against ``torch.unique``.
"""

from __future__ import annotations

import argparse
import time

import torch
from _common import KITCHEN, KITCHEN_COLOR_K, emit, median_time, require

from perfception.geometry.depth_init import InitConfig, run_init
from perfception.geometry.readers import open_scene
from perfception.radiance.grid.initialization import initial_grid
from perfception.radiance.presets import preset
from perfception.radiance.train.fitter import Fitter
from perfception.radiance.train.losses import add_tv_grad_, add_tv_grads_, sample_tv_rows, tv_norm
from perfception.radiance.train.step import union_rows
from perfception.radiance.train.views import ViewSet, split_indices


def median_ms(fn, n: int = 20) -> float:
    return 1e3 * median_time(fn, n, warmup=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--smoke", action="store_true", help="2 measured steps, in seconds")
    args = ap.parse_args()
    if args.smoke:
        args.steps = 2
    scene = open_scene(require(KITCHEN, "the 7-Scenes kitchen sample"), color_intrinsics=KITCHEN_COLOR_K)
    init = run_init(scene, InitConfig(image_size=(640, 480), grid_resolution=256), show_progress=False)
    train, _ = split_indices(len(scene), "every:10")
    views = ViewSet.from_scene(scene, train, (640, 480))
    cfg = preset(
        "quick", resolution=256, steps=6000, image_size=(640, 480), background={"color": "black", "eval_color": "black"}
    )
    fitter = Fitter(cfg, views, initial_grid(views.cameras, 256, "grid", init.grid, cfg.grid.init_density))
    for _ in range(5):
        fitter.advance()
    fitter.phase_seconds.clear()
    t = time.perf_counter()
    for _ in range(args.steps):
        fitter.advance()
    step_ms = 1e3 * (time.perf_counter() - t) / args.steps
    phases = {k: 1e3 * v / args.steps for k, v in fitter.phase_seconds.items()}

    grid = fitter.grid
    gen = torch.Generator().manual_seed(1)
    base = sample_tv_rows(grid, cfg.loss.tv_fraction, gen)
    norm = tv_norm(grid, cfg.loss.tv_fraction)
    gd, gs = torch.zeros_like(grid.density), torch.zeros_like(grid.sh)

    wd, ws = cfg.loss.lambda_tv_density, cfg.loss.lambda_tv_sh

    def tv_torch():
        add_tv_grad_(grid, grid.density[:, None], gd[:, None], wd, base, norm)
        add_tv_grad_(grid, grid.sh, gs, ws, base, norm)

    def tv_fused():
        add_tv_grads_(grid, gd, gs, weight_density=wd, weight_sh=ws, base_rows=base, norm=norm)

    tv = {"fused_ms": median_ms(tv_fused), "torch_ms": median_ms(tv_torch)}
    touched = torch.randint(0, grid.num_voxels, (150_000,), generator=gen)
    union = {
        "mask_ms": median_ms(lambda: union_rows(grid.num_voxels, touched, base)),
        "unique_ms": median_ms(lambda: torch.unique(torch.cat([touched, base]))),
    }
    out = {
        "voxels": grid.num_voxels,
        "threads": torch.get_num_threads(),
        "batch_size": cfg.optim.batch_size,
        "step_ms": step_ms,
        "phase_ms": phases,
        "tv": {**tv, "speedup": tv["torch_ms"] / tv["fused_ms"]},
        "row_union": {**union, "speedup": union["unique_ms"] / union["mask_ms"]},
    }
    emit(
        out,
        args.json,
        [
            f"kitchen 640x480, 256^3 ({grid.num_voxels} voxels), {cfg.optim.batch_size} rays/step, {out['threads']} "
            f"threads: {step_ms:.1f} ms/step over {args.steps} steps",
            "  " + ", ".join(f"{k} {v:.2f} ms" for k, v in phases.items()),
            f"  TV: fused {tv['fused_ms']:.2f} ms against the PyTorch path {tv['torch_ms']:.2f} ms "
            f"({out['tv']['speedup']:.1f}x)",
            f"  touched-row union: mask {union['mask_ms']:.2f} ms against torch.unique {union['unique_ms']:.2f} ms "
            f"({out['row_union']['speedup']:.1f}x)",
        ],
    )


if __name__ == "__main__":
    main()
