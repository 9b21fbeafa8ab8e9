#!/usr/bin/env python3
"""Speed of the depth-initialisation stage against Open3D's TSDF integration.

    python bench/init_from_depth.py [--json] [--repeats N]

On the 100 frames of the 7-Scenes kitchen sample (640x480), in one process.

* ``end_to_end``: the whole init stage as users run it (``run_init``: frames
  read on two threads, blur check, about 6,500 strided depth points per
  frame, downsample, components, grid) against reading the frames the same
  way and integrating every pixel into a VoxelBlockGrid TSDF (2 cm voxels)
  plus its surface extraction. Not like for like: the two sides unproject
  different numbers of pixels. Goal: the stage at least as fast.
* ``like_for_like``: both sides on the same frames already in memory (read
  once, beforehand), every valid pixel of every frame: the init stage's
  unprojection at full density (stride 1) plus its downsample, components
  and grid, against TSDF integration plus extraction.
* ``like_for_like_strided``: the same at the stage's own pixel budget: the
  init stage's strided unprojection against a TSDF integrating the depth
  maps subsampled by the same stride (nearest neighbour, intrinsics scaled),
  about the same number of pixels per frame.
* ``split``: seconds of each part, best of N: reading (2 threads and 1),
  blur check, unprojection (strided and full), downsample + components,
  grid; TSDF integration and extraction.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import KITCHEN, emit, require

from perfception.geometry.depth_init import InitConfig, occupancy_from_points, remove_outliers, run_init
from perfception.geometry.depth_init.blur import laplacian_variance
from perfception.geometry.depth_init.pointcloud import PointCloud, unproject_frame
from perfception.geometry.depth_init.tsdf import TsdfConfig, TsdfIntegrator
from perfception.geometry.readers import open_scene


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def read_frames(scene, workers: int) -> list:
    return [f for _, f in scene.iter_frames(workers=workers)]


def init_parts(frames, cfg: InitConfig, budget: int) -> dict:
    """The init stage's compute on frames in memory, part by part (the steps
    ``run_init`` calls); ``budget`` points per frame (0: every valid pixel)."""
    rng = np.random.default_rng(cfg.seed)
    t = {}
    t["blur"], _ = timed(lambda: [laplacian_variance(f.color) for f in frames])
    t["unproject"], clouds = timed(lambda: [unproject_frame(f, cfg.max_depth, budget, rng) for f in frames])
    raw = PointCloud.concatenate(clouds)

    t["voxels_components"], outliers = timed(lambda: remove_outliers(raw, cfg))
    t["grid"], _ = timed(lambda: occupancy_from_points(raw.positions[outliers.raw_kept], cfg))
    t["points"] = len(raw)
    return t


def stride_for(frames, cfg: InitConfig) -> int:
    """The pixel stride ``unproject_frame`` takes for the median frame."""
    valid = np.median([np.count_nonzero((f.depth > 0) & (f.depth <= cfg.max_depth)) for f in frames])
    return max(1, int(np.sqrt(valid / (1.3 * cfg.points_per_frame))))


def tsdf_parts(frames) -> dict:
    tsdf = TsdfIntegrator(TsdfConfig())
    integrate, _ = timed(lambda: [tsdf.integrate(f) for f in frames])
    extract, pts = timed(tsdf.surface_points)
    return {"integrate": integrate, "extract": extract, "surface_points": len(pts)}


def best(runs: list, key: str) -> float:
    return min(r[key] for r in runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    scene = open_scene(require(KITCHEN, "the 7-Scenes kitchen sample"))
    n = len(scene)
    cfg = InitConfig()
    run_init(scene, cfg, show_progress=False)  # warm the file cache and Open3D

    def end_to_end_tsdf():
        tsdf = TsdfIntegrator(TsdfConfig())
        for _, frame in scene.iter_frames(workers=cfg.io_workers):
            tsdf.integrate(frame)
        tsdf.surface_points()

    init_s = min(timed(lambda: run_init(scene, cfg, show_progress=False))[0] for _ in range(args.repeats))
    tsdf_s = min(timed(end_to_end_tsdf)[0] for _ in range(args.repeats))
    read2 = min(timed(lambda: read_frames(scene, 2))[0] for _ in range(args.repeats))
    read1 = min(timed(lambda: read_frames(scene, 1))[0] for _ in range(args.repeats))
    frames = read_frames(scene, 2)
    pixels = int(sum(np.count_nonzero((f.depth > 0) & (f.depth <= cfg.max_depth)) for f in frames))
    strided = [init_parts(frames, cfg, cfg.points_per_frame) for _ in range(args.repeats)]
    full = [init_parts(frames, cfg, 0) for _ in range(args.repeats)]
    tsdf = [tsdf_parts(frames) for _ in range(args.repeats)]
    stride = stride_for(frames, cfg)
    small = [f.resized(f.camera.width // stride, f.camera.height // stride) for f in frames]
    small_pixels = int(sum(np.count_nonzero((f.depth > 0) & (f.depth <= cfg.max_depth)) for f in small))
    tsdf_small = [tsdf_parts(small) for _ in range(args.repeats)]

    def total(runs):
        return best(runs, "unproject") + best(runs, "voxels_components") + best(runs, "grid")

    init_full_s = total(full) + best(full, "blur")
    tsdf_compute_s = best(tsdf, "integrate") + best(tsdf, "extract")
    init_strided_s = total(strided) + best(strided, "blur")
    tsdf_small_s = best(tsdf_small, "integrate") + best(tsdf_small, "extract")
    result = {
        "frames": n,
        "valid_pixels": pixels,
        "end_to_end": {"init_fps": n / init_s, "tsdf_fps": n / tsdf_s, "ratio": tsdf_s / init_s},
        "like_for_like": {
            "init_fps": n / init_full_s,
            "tsdf_fps": n / tsdf_compute_s,
            "ratio": tsdf_compute_s / init_full_s,
            "init_points": full[0]["points"],
            "tsdf_surface_points": tsdf[0]["surface_points"],
        },
        "like_for_like_strided": {
            "stride": stride,
            "init_points": strided[0]["points"],
            "tsdf_pixels": small_pixels,
            "init_fps": n / init_strided_s,
            "tsdf_fps": n / tsdf_small_s,
            "ratio": tsdf_small_s / init_strided_s,
        },
        "split_seconds": {
            "read_2_threads": read2,
            "read_1_thread": read1,
            "blur": best(strided, "blur"),
            "unproject_strided": best(strided, "unproject"),
            "unproject_full": best(full, "unproject"),
            "voxels_components_strided": best(strided, "voxels_components"),
            "voxels_components_full": best(full, "voxels_components"),
            "grid_strided": best(strided, "grid"),
            "grid_full": best(full, "grid"),
            "tsdf_integrate": best(tsdf, "integrate"),
            "tsdf_extract": best(tsdf, "extract"),
            "tsdf_integrate_strided": best(tsdf_small, "integrate"),
            "tsdf_extract_strided": best(tsdf_small, "extract"),
        },
        # The figure earlier READMEs quoted (init stage / TSDF side, each end to end).
        "ratio": tsdf_s / init_s,
    }
    sp = result["split_seconds"]
    emit(
        result,
        args.json,
        [
            f"kitchen, {n} frames at 640x480 ({pixels / n:.0f} valid depth pixels per frame), best of {args.repeats}, "
            "seconds:",
            f"  end to end (as users run them; not like for like: {cfg.points_per_frame} points/frame against every "
            "pixel):",
            f"    init stage {init_s:6.2f} s ({n / init_s:6.1f} frames/s)   read + TSDF + extract {tsdf_s:6.2f} s "
            f"({n / tsdf_s:6.1f} frames/s)   ratio {result['ratio']:.2f}x",
            "  like for like (same frames in memory, every valid pixel):",
            f"    init (blur + unproject + voxels + components + grid) {init_full_s:6.2f} s   TSDF (integrate + "
            f"extract) {tsdf_compute_s:6.2f} s   ratio {result['like_for_like']['ratio']:.2f}x",
            f"  like for like at the stage's budget (frames in memory; {strided[0]['points'] / n:.0f} points/frame "
            f"against depth maps at stride {stride}, {small_pixels / n:.0f} valid pixels/frame):",
            f"    init {init_strided_s:6.2f} s   TSDF (integrate + extract) {tsdf_small_s:6.2f} s   ratio "
            f"{result['like_for_like_strided']['ratio']:.2f}x",
            "  split:",
            f"    reading: {sp['read_2_threads']:.2f} s on 2 threads, {sp['read_1_thread']:.2f} s on 1",
            f"    init, strided / full: blur {sp['blur']:.2f}, unproject {sp['unproject_strided']:.2f} / "
            f"{sp['unproject_full']:.2f}, voxels + components {sp['voxels_components_strided']:.2f} / "
            f"{sp['voxels_components_full']:.2f}, grid {sp['grid_strided']:.2f} / {sp['grid_full']:.2f}",
            f"    TSDF, every pixel / strided: integrate {sp['tsdf_integrate']:.2f} / "
            f"{sp['tsdf_integrate_strided']:.2f}, extract {sp['tsdf_extract']:.2f} / {sp['tsdf_extract_strided']:.2f}",
        ],
    )


if __name__ == "__main__":
    main()
