#!/usr/bin/env python3
"""Speed of the depth-initialisation stage against Open3D's TSDF integration.

    python bench/init_from_depth.py [--json] [--repeats N]

On the 100 frames of the 7-Scenes kitchen sample (640x480), in one process:
the whole init stage (read, blur check, unproject, downsample, components,
grid) and a VoxelBlockGrid TSDF integration of the same frames (read and
integrate, 2 cm voxels), each as frames per second, best of N runs, and
their ratio. Goal: the init stage at least as fast as the TSDF integration.
"""

from __future__ import annotations

import argparse
import time

from _common import KITCHEN, emit, require

from perfception.geometry.depth_init import InitConfig, run_init
from perfception.geometry.readers import open_scene
from perfception.geometry.tsdf import TsdfConfig, TsdfIntegrator


def time_init(scene) -> float:
    t = time.perf_counter()
    run_init(scene, InitConfig(), show_progress=False)
    return time.perf_counter() - t


def time_tsdf(scene) -> tuple[float, float]:
    t = time.perf_counter()
    tsdf = TsdfIntegrator(TsdfConfig())
    for frame in scene:
        tsdf.integrate(frame)
    tsdf.surface_points()
    return time.perf_counter() - t, tsdf.seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    scene = open_scene(require(KITCHEN, "the 7-Scenes kitchen sample"))
    n = len(scene)
    time_init(scene)  # warm the file cache and Open3D
    init_s = min(time_init(scene) for _ in range(args.repeats))
    tsdf_runs = [time_tsdf(scene) for _ in range(args.repeats)]
    tsdf_s = min(r[0] for r in tsdf_runs)
    integrate_s = min(r[1] for r in tsdf_runs)
    result = {
        "frames": n,
        "init_fps": n / init_s,
        "tsdf_fps": n / tsdf_s,
        "tsdf_integrate_only_fps": n / integrate_s,
        "ratio": (n / init_s) / (n / tsdf_s),
    }
    emit(result, args.json, [
        f"kitchen, {n} frames at 640x480, best of {args.repeats}:",
        f"  init stage (read + blur + unproject + voxels + components + grid): {result['init_fps']:7.1f} frames/s",
        f"  Open3D VoxelBlockGrid TSDF (read + integrate + extract):           {result['tsdf_fps']:7.1f} frames/s",
        f"  (TSDF integration calls alone:                                     {result['tsdf_integrate_only_fps']:7.1f} frames/s)",
        f"  ratio init / TSDF: {result['ratio']:.2f}x",
    ])


if __name__ == "__main__":
    main()
