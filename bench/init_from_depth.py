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
* ``split``: seconds of each part, the median of the rounds: reading (2 threads and 1),
  blur check, unprojection (strided and full), downsample + components,
  grid; TSDF integration and extraction.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _common import KITCHEN, emit, require
from _timing import spread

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
    """The median over the rounds of one part's seconds."""
    return statistics.median(r[key] for r in runs)


def _x(s: dict) -> str:
    return f"{s['median']:.2f}x ({s['range'][0]:.2f}-{s['range'][1]:.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=5, help="rounds, every side once a round")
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

    frames = read_frames(scene, 2)
    pixels = int(sum(np.count_nonzero((f.depth > 0) & (f.depth <= cfg.max_depth)) for f in frames))
    stride = stride_for(frames, cfg)
    small = [f.resized(f.camera.width // stride, f.camera.height // stride) for f in frames]
    small_pixels = int(sum(np.count_nonzero((f.depth > 0) & (f.depth <= cfg.max_depth)) for f in small))
    # Every side once a round, in turn: each ratio is taken within a round.
    runs: dict = {k: [] for k in ("init", "tsdf", "read2", "read1", "strided", "full", "tsdf_full", "tsdf_small")}
    for _ in range(args.repeats):
        runs["init"].append(timed(lambda: run_init(scene, cfg, show_progress=False))[0])
        runs["tsdf"].append(timed(end_to_end_tsdf)[0])
        runs["read2"].append(timed(lambda: read_frames(scene, 2))[0])
        runs["read1"].append(timed(lambda: read_frames(scene, 1))[0])
        runs["strided"].append(init_parts(frames, cfg, cfg.points_per_frame))
        runs["full"].append(init_parts(frames, cfg, 0))
        runs["tsdf_full"].append(tsdf_parts(frames))
        runs["tsdf_small"].append(tsdf_parts(small))
    strided, full, tsdf = runs["strided"], runs["full"], runs["tsdf_full"]

    def init_total(r: dict) -> float:
        return r["unproject"] + r["voxels_components"] + r["grid"] + r["blur"]

    def tsdf_total(r: dict) -> float:
        return r["integrate"] + r["extract"]

    def ratios(num: list, den: list) -> dict:
        return spread([a / b for a, b in zip(num, den, strict=True)])

    end_to_end = ratios(runs["tsdf"], runs["init"])
    like = ratios([tsdf_total(r) for r in tsdf], [init_total(r) for r in full])
    like_strided = ratios([tsdf_total(r) for r in runs["tsdf_small"]], [init_total(r) for r in strided])
    init_s, tsdf_s = statistics.median(runs["init"]), statistics.median(runs["tsdf"])
    init_full_s = statistics.median(init_total(r) for r in full)
    tsdf_compute_s = statistics.median(tsdf_total(r) for r in tsdf)
    init_strided_s = statistics.median(init_total(r) for r in strided)
    tsdf_small_s = statistics.median(tsdf_total(r) for r in runs["tsdf_small"])
    read2, read1 = statistics.median(runs["read2"]), statistics.median(runs["read1"])
    tsdf_small = runs["tsdf_small"]
    result = {
        "frames": n,
        "valid_pixels": pixels,
        "rounds": args.repeats,
        "end_to_end": {"init_fps": n / init_s, "tsdf_fps": n / tsdf_s, "ratio": end_to_end},
        "like_for_like": {
            "init_fps": n / init_full_s,
            "tsdf_fps": n / tsdf_compute_s,
            "ratio": like,
            "init_points": full[0]["points"],
            "tsdf_surface_points": tsdf[0]["surface_points"],
        },
        "like_for_like_strided": {
            "stride": stride,
            "init_points": strided[0]["points"],
            "tsdf_pixels": small_pixels,
            "init_fps": n / init_strided_s,
            "tsdf_fps": n / tsdf_small_s,
            "ratio": like_strided,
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
        "ratio": end_to_end,
    }
    sp = result["split_seconds"]
    emit(
        result,
        args.json,
        [
            f"kitchen, {n} frames at 640x480 ({pixels / n:.0f} valid depth pixels per frame), medians of "
            f"{args.repeats} rounds, seconds (ratios: median, range over the rounds):",
            f"  end to end (as users run them; not like for like: {cfg.points_per_frame} points/frame against every "
            "pixel):",
            f"    init stage {init_s:6.2f} s ({n / init_s:6.1f} frames/s)   read + TSDF + extract {tsdf_s:6.2f} s "
            f"({n / tsdf_s:6.1f} frames/s)   ratio {_x(end_to_end)}",
            "  like for like (same frames in memory, every valid pixel):",
            f"    init (blur + unproject + voxels + components + grid) {init_full_s:6.2f} s   TSDF (integrate + "
            f"extract) {tsdf_compute_s:6.2f} s   ratio {_x(like)}",
            f"  like for like at the stage's budget (frames in memory; {strided[0]['points'] / n:.0f} points/frame "
            f"against depth maps at stride {stride}, {small_pixels / n:.0f} valid pixels/frame):",
            f"    init {init_strided_s:6.2f} s   TSDF (integrate + extract) {tsdf_small_s:6.2f} s   ratio "
            f"{_x(like_strided)}",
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
