#!/usr/bin/env python3
"""Training-step throughput: our fitter against a naive dense PyTorch Plenoxel.

    python bench/fit_throughput.py [--json] [--steps N]

The grid: the kitchen's depth-initialised 128^3 occupancy, dilated to about
15 % of the voxels, random densities in [0, 40] and SH. The rays: 4,096
training rays of the kitchen at 320x240 per step (the same rays for every
implementation). A sample is a point of the 0.5-voxel lattice along a ray
inside the grid box; samples/s = those samples / step time (forward,
backward and, for ours, the RMSProp update is not included in either).

* ours (kernel): the fused C++/OpenMP step (empty-space skipping, early
  termination, per-thread gradient buffers);
* ours (torch): the vectorised PyTorch path (custom autograd gathers);
* naive: a dense R^3 grid sampled with ``grid_sample`` at every lattice
  sample, composited with cumprod, autograd backward.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
import torch.nn.functional as F
from _common import KITCHEN, emit, require

from perfception.geometry.depth_init import InitConfig, run_init
from perfception.geometry.readers import open_scene
from perfception.radiance.backend import TrainStep
from perfception.radiance.grid import PlenoxelGrid
from perfception.radiance.rays import STEP, to_grid_space
from perfception.radiance.render_torch import lattice_samples
from perfception.radiance.sh import SH_DIM, sh_basis
from perfception.radiance.views import RaySampler, ViewSet


def build(seed: int = 0):
    scene = open_scene(require(KITCHEN, "the 7-Scenes kitchen sample"))
    init = run_init(scene, InitConfig(image_size=(320, 240), grid_resolution=128), show_progress=False)
    occ = init.grid
    steps = 0
    while len(occ) < 0.15 * 128**3:
        occ = occ.dilated(1)
        steps += 1
    g = torch.Generator().manual_seed(seed)
    grid = PlenoxelGrid.from_occupancy(occ)
    grid = grid.with_data(torch.rand(grid.num_voxels, generator=g) * 40, torch.randn(grid.num_voxels, 27, generator=g) * 0.3)
    views = ViewSet.from_scene(scene, list(range(0, 100, 2)), (320, 240))
    rays, target = RaySampler(views).sample(4096, g, torch.zeros(4096, 3))
    return grid, to_grid_space(rays, grid.world_to_grid, 128), target


def naive_step(dense_d, dense_sh, rays, target, r):
    ray, t = lattice_samples(rays, STEP)
    pos = rays.origins[ray] + t[:, None] * rays.dirs[ray]
    coords = (pos.clamp(0, r - 1) / (r - 1) * 2 - 1).flip(-1)  # grid_sample wants (z, y, x) -> (W, H, D) order
    g = coords.view(1, -1, 1, 1, 3)
    sig = F.grid_sample(dense_d, g, align_corners=True).view(-1)
    shv = F.grid_sample(dense_sh, g, align_corners=True).view(27, -1).t()
    basis = sh_basis(rays.dirs)[ray]
    col = torch.clamp_min((shv.view(-1, 3, SH_DIM) * basis[:, None]).sum(-1) + 0.5, 0)
    a = torch.relu(sig) * (STEP * 2.0 / r)
    n = torch.bincount(ray, minlength=len(rays.origins))
    # Pad to (rays, max samples) for the cumulative product.
    m = int(n.max())
    idx = torch.arange(len(ray)) - (torch.cumsum(n, 0) - n)[ray]
    A = torch.zeros(len(n), m).index_put((ray, idx), a)
    C = torch.zeros(len(n), m, 3).index_put((ray, idx), col)
    alpha = 1 - torch.exp(-A)
    trans = torch.cumprod(torch.cat([torch.ones(len(n), 1), 1 - alpha[:, :-1] + 1e-10], 1), 1)
    rgb = ((trans * alpha)[..., None] * C).sum(1)
    loss = ((rgb - target) ** 2).mean()
    loss.backward()
    return len(ray)


def median_time(fn, steps, warmup=3):
    # Warm-up calls fault in the gradient buffers' pages and fill caches; the
    # fitter runs thousands of steps, so steady state is what counts.
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(steps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    grid, rays, target = build()
    r = grid.resolution
    bg = torch.zeros(len(target), 3)
    occupancy = grid.num_voxels / r**3
    kernel = TrainStep("kernel")
    res = kernel(grid, rays, target, bg)
    samples = res.samples_in_box
    t_kernel = median_time(lambda: kernel(grid, rays, target, bg), args.steps)
    torch_path = TrainStep("torch")
    t_torch = median_time(lambda: torch_path(grid, rays, target, bg), max(2, args.steps // 4), warmup=1)
    dense_d = torch.zeros(1, 1, r, r, r)
    dense_sh = torch.zeros(1, 27, r, r, r)
    c = grid.coords
    dense_d[0, 0, c[:, 0], c[:, 1], c[:, 2]] = grid.density
    dense_sh[0, :, c[:, 0], c[:, 1], c[:, 2]] = grid.sh.t()
    dense_d.requires_grad_(True)
    dense_sh.requires_grad_(True)

    def naive():
        dense_d.grad = dense_sh.grad = None
        naive_step(dense_d, dense_sh, rays, target, r)

    t_naive = median_time(naive, max(2, args.steps // 4), warmup=1)
    out = {
        "samples_per_step": samples,
        "occupancy": occupancy,
        "rays_per_step": len(target),
        "threads": torch.get_num_threads(),
        "samples_per_s": samples / t_kernel,
        "torch_path_samples_per_s": samples / t_torch,
        "baseline_samples_per_s": samples / t_naive,
        "ratio": t_naive / t_kernel,
        "torch_path_ratio": t_naive / t_torch,
        "step_ms": {"kernel": t_kernel * 1e3, "torch": t_torch * 1e3, "naive": t_naive * 1e3},
        "samples_evaluated_per_step": res.samples_used,
    }
    emit(out, args.json, [
        f"128^3 grid, {occupancy * 100:.1f}% occupied, {len(target)} rays/step, {samples} lattice samples/step ({res.samples_used} in occupied cells), {out['threads']} threads",
        f"  ours (fused kernel): {out['samples_per_s'] / 1e6:7.2f} M samples/s  ({t_kernel * 1e3:.1f} ms/step)",
        f"  ours (PyTorch path): {out['torch_path_samples_per_s'] / 1e6:7.2f} M samples/s  ({t_torch * 1e3:.1f} ms/step)",
        f"  naive dense grid_sample + autograd: {out['baseline_samples_per_s'] / 1e6:7.2f} M samples/s  ({t_naive * 1e3:.1f} ms/step)",
        f"  ratio kernel / naive: {out['ratio']:.1f}x   PyTorch path / naive: {out['torch_path_ratio']:.1f}x",
    ])


if __name__ == "__main__":
    main()
