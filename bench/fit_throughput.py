#!/usr/bin/env python3
"""Training-step throughput: our fitter against a naive dense PyTorch Plenoxel.

    python bench/fit_throughput.py [--json] [--steps N]

The grid: the kitchen's depth-initialised 128^3 occupancy, dilated to about
15 % of the voxels, random densities in [0, 40] and SH. The rays: 4,096
training rays of the kitchen at 320x240 per step (the same rays for every
implementation). Every figure is per step of forward + backward (the RMSProp update is in
none of them), on all the process's threads:

* ``box_samples_per_s``: lattice samples (points every 0.5 voxel along a ray
  inside the grid box) per second: the naive baseline evaluates all of them;
  the kernel skips the empty and early-stopped ones, so this is the
  throughput a user sees against a dense implementation;
* ``occupied_samples_per_s``: samples in cells with a voxel at some corner,
  the ones the kernel actually interpolates;
* ``rays_per_s``: training rays per second;
* ``modelled_traffic_over_copy_bandwidth``: the kernel's memory traffic, modelled as the bytes
  each visited cell must move (8 corner links, densities and SH rows read,
  8 gradient rows read and written) times cells/s, against the copy
  bandwidth (read + write) of ``Tensor.copy_`` on 512 MB measured in the
  same run. It is a model, not a measurement: the rows are shared by
  neighbouring rays, so much of it hits cache and the figure can exceed 1.
* ``torch_path_ratio``: PyTorch-path step time over the kernel's: the fair
  baseline (the same sparse grid, empty-space skipping and early stop, in
  plain PyTorch, on the same threads); ``ratio`` the same against the naive
  dense baseline. The three take turns for ``--rounds`` rounds (one more
  uncounted first); each ratio is the median of the rounds' ratios, with
  their range, and each step time the median over the rounds.

* ours (kernel): the fused C++/OpenMP step (empty-space skipping, early
  termination, per-thread gradient buffers);
* ours (torch): the vectorised PyTorch path (custom autograd gathers);
* naive: a dense R^3 grid sampled with ``grid_sample`` at every lattice
  sample, composited with cumprod, autograd backward. PyTorch's CPU 3D grid
  sampler parallelises over the batch only, so the samples are split into
  one batch per thread (the grid expanded, not copied): the baseline gets
  the same cores as the kernel.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from _common import KITCHEN, emit, median_time, require
from _timing import interleaved, ratio_spread, spread

from perfception.geometry.depth_init import InitConfig, run_init
from perfception.geometry.readers import open_scene
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
from perfception.radiance.grid.sh import SH_DIM, sh_basis
from perfception.radiance.render.rays import STEP, to_grid_space
from perfception.radiance.render.torch_renderer import lattice_samples
from perfception.radiance.train.step import TrainStep
from perfception.radiance.train.views import RaySampler, ViewSet


def build(seed: int = 0, resolution: int = 128, n_rays: int = 4096, view_step: int = 2):
    """The bench's grid (``resolution``^3, about 15 % occupied, random
    densities and SH), ``n_rays`` training rays of the kitchen's every
    ``view_step``-th frame at 320x240 in grid space, and their colours."""
    scene = open_scene(require(KITCHEN, "the 7-Scenes kitchen sample"))
    init = run_init(scene, InitConfig(image_size=(320, 240), grid_resolution=resolution), show_progress=False)
    occ = init.grid
    steps = 0
    while len(occ) < 0.15 * resolution**3:
        occ = occ.dilated(1)
        steps += 1
    g = torch.Generator().manual_seed(seed)
    grid = PlenoxelGrid.from_occupancy(occ)
    grid = grid.with_data(
        torch.rand(grid.num_voxels, generator=g) * 40, torch.randn(grid.num_voxels, 27, generator=g) * 0.3
    )
    views = ViewSet.from_scene(scene, list(range(0, 100, view_step)), (320, 240))
    rays, target = RaySampler(views).sample(n_rays, g, torch.zeros(n_rays, 3))
    return grid, to_grid_space(rays, grid.world_to_grid, resolution), target


def _sample_all_cores(dense: torch.Tensor, coords: torch.Tensor, threads: int) -> torch.Tensor:
    """``grid_sample`` of (S, 3) points, split into one batch per thread:
    returns (S, C). The grid is expanded (a view) to the batch."""
    s = len(coords)
    per = -(-s // threads)
    padded = torch.cat([coords, coords.new_zeros(per * threads - s, 3)]).view(threads, per, 1, 1, 3)
    out = F.grid_sample(dense.expand(threads, *dense.shape[1:]), padded, align_corners=True)  # (T, C, per, 1, 1)
    return out.view(threads, dense.shape[1], per).permute(0, 2, 1).reshape(threads * per, -1)[:s]


def naive_step(dense_d, dense_sh, rays, target, r, threads: int = 1):
    ray, t = lattice_samples(rays, STEP)
    pos = rays.origins[ray] + t[:, None] * rays.dirs[ray]
    coords = (pos.clamp(0, r - 1) / (r - 1) * 2 - 1).flip(-1)  # grid_sample wants (z, y, x) -> (W, H, D) order
    sig = _sample_all_cores(dense_d, coords, threads)[:, 0]
    shv = _sample_all_cores(dense_sh, coords, threads)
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


def cells_visited(grid: PlenoxelGrid, rays) -> int:
    """Distinct (ray, occupied cell) visits on the lattice: the kernel loads a
    cell's 8 corners once and reuses them for its consecutive samples."""
    ray, t = lattice_samples(rays, STEP)
    r = grid.resolution
    p = (rays.origins[ray] + t[:, None] * rays.dirs[ray]).clamp(0.0, r - 1.0)
    lo = p.floor().long().clamp(max=r - 2)
    occ = grid.cell_occupancy()[lo[:, 0], lo[:, 1], lo[:, 2]].bool()
    key = ((ray * (r - 1) + lo[:, 0]) * (r - 1) + lo[:, 1]) * (r - 1) + lo[:, 2]
    key = key[occ]
    return int((key[1:] != key[:-1]).sum()) + int(len(key) > 0)


#: Bytes one cell visit must move: 8 int32 links, 8 float32 densities and 8
#: SH rows (27 float32) read; 8 density and SH gradient rows read and written.
CELL_BYTES = 8 * (4 + 4 + 27 * 4) + 8 * 2 * (4 + 27 * 4)


def copy_bandwidth(mb: int = 512, repeats: int = 5) -> float:
    """Read + write bytes/s of a large float32 ``copy_`` on all threads."""
    src = torch.rand(mb * 2**18)
    dst = torch.empty_like(src)
    dst.copy_(src)
    best = min(_timed(lambda: dst.copy_(src)) for _ in range(repeats))
    return 2 * src.numel() * 4 / best


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _x(s: dict) -> str:
    return f"{s['median']:.1f}x ({s['range'][0]:.1f}-{s['range'][1]:.1f} over the rounds)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=20, help="kernel steps in all (spread over the rounds)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the three implementations")
    ap.add_argument("--smoke", action="store_true", help="a 32^3 grid, 256 rays, 2 rounds: seconds, for the tests")
    args = ap.parse_args()
    if args.smoke:
        args.steps, args.rounds = 2, 2
    grid, rays, target = build(**(dict(resolution=32, n_rays=256, view_step=25) if args.smoke else {}))
    r = grid.resolution
    bg = torch.zeros(len(target), 3)
    occupancy = grid.num_voxels / r**3
    kernel = TrainStep("kernel")
    res = kernel(grid, rays, target, bg)
    samples = res.samples_in_box
    torch_path = TrainStep("torch")
    dense_d = torch.zeros(1, 1, r, r, r)
    dense_sh = torch.zeros(1, 27, r, r, r)
    c = grid.coords
    dense_d[0, 0, c[:, 0], c[:, 1], c[:, 2]] = grid.density
    dense_sh[0, :, c[:, 0], c[:, 1], c[:, 2]] = grid.sh.t()
    dense_d.requires_grad_(True)
    dense_sh.requires_grad_(True)

    threads = torch.get_num_threads()

    def naive_with(n_batches):
        def run():
            dense_d.grad = dense_sh.grad = None
            naive_step(dense_d, dense_sh, rays, target, r, n_batches)

        return run

    times = interleaved(
        {
            "kernel": lambda: kernel(grid, rays, target, bg),
            "torch": lambda: torch_path(grid, rays, target, bg),
            "naive": naive_with(threads),
        },
        args.rounds,
        calls={"kernel": max(1, args.steps // args.rounds)},
    )
    steps = {k: spread(v) for k, v in times.items()}
    t_kernel, t_torch, t_naive = (steps[k]["median"] for k in ("kernel", "torch", "naive"))
    t_naive_1 = median_time(naive_with(1), 2, warmup=1)  # the old, one-batch baseline, for the record
    cells = cells_visited(grid, rays)
    bandwidth = copy_bandwidth()
    traffic = cells * CELL_BYTES / t_kernel
    occupied = res.samples_used
    out = {
        "threads": threads,
        "rays_per_step": len(target),
        "occupancy": occupancy,
        "box_samples_per_step": samples,
        "occupied_samples_per_step": occupied,
        "cells_per_step": cells,
        # the headline: what the kernel does per second of the work it cannot skip
        "rays_per_s": len(target) / t_kernel,
        "occupied_samples_per_s": occupied / t_kernel,
        # the fair baseline: the same sparse grid, empty-space skipping and early stop in plain PyTorch
        "rounds": args.rounds,
        "torch_path_ratio": ratio_spread(times, "torch", "kernel"),
        # the dense baseline: grid_sample at every lattice sample (no skipping)
        "ratio": ratio_spread(times, "naive", "kernel"),
        "box_samples_per_s": samples / t_kernel,
        "torch_path_box_samples_per_s": samples / t_torch,
        "naive_box_samples_per_s": samples / t_naive,
        "modelled_traffic_over_copy_bandwidth": traffic / bandwidth,
        "modelled_traffic_bytes_per_s": traffic,
        "copy_bandwidth_bytes_per_s": bandwidth,
        "one_batch_baseline_ratio": t_naive_1 / t_kernel,
        "step_ms": {
            **{k: spread([1e3 * t for t in v]) for k, v in times.items()},
            "naive_one_batch": t_naive_1 * 1e3,
        },
    }
    emit(
        out,
        args.json,
        [
            f"{r}^3 grid, {occupancy * 100:.1f}% occupied, {len(target)} rays/step, {threads} threads for every "
            "implementation",
            f"  per step: {samples} lattice samples in the box, {occupied} in occupied cells "
            f"({occupied / samples * 100:.0f}%), {cells} cell visits",
            f"  ours (fused kernel): {t_kernel * 1e3:7.1f} ms/step  {out['rays_per_s'] / 1e3:6.1f} k rays/s  "
            f"{out['occupied_samples_per_s'] / 1e6:6.2f} M occupied samples/s",
            "  ours (PyTorch path, the fair baseline: same sparse grid, skipping and early stop): "
            f"{t_torch * 1e3:7.1f} ms/step  -> kernel {_x(out['torch_path_ratio'])} faster",
            f"  naive dense grid_sample + autograd, {threads} batches (no skipping): {t_naive * 1e3:7.1f} ms/step  -> "
            f"kernel {_x(out['ratio'])} faster (one batch: {t_naive_1 * 1e3:.1f} ms)",
            f"  box samples/s (counting the ones the kernel skips): kernel {out['box_samples_per_s'] / 1e6:.2f} M, "
            f"PyTorch path {out['torch_path_box_samples_per_s'] / 1e6:.2f} M, naive "
            f"{out['naive_box_samples_per_s'] / 1e6:.2f} M",
            f"  modelled traffic {traffic / 1e9:.1f} GB/s ({CELL_BYTES} B per cell visit, much of it from cache) over "
            f"{bandwidth / 1e9:.1f} GB/s copy bandwidth: {out['modelled_traffic_over_copy_bandwidth']:.2f} (not a "
            "measured fraction; above 1 means the rows are served from cache)",
        ],
    )


if __name__ == "__main__":
    main()
