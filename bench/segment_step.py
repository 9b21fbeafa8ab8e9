#!/usr/bin/env python3
"""Seconds per segmentation training iteration on a ScanNet-sized room.

    python bench/segment_step.py [--json] [--threads 1 2] [--iterations N] [--model Res16UNet34C]

The step that ``apps/segment.py train`` runs (``SegmentTrainer.train_step``: batch
building with the training augmentations, voxelisation, the network forward
and backward, cross-entropy, SGD), on one room of about 110k voxels at 2 cm
(the surface voxels of ``bench/sparse_conv.py``'s scene: planes and sphere
shells in a 5 m cube, the size of a ScanNet scan at that voxel size), batch
1, colour features, labels from the room's parts. Each thread count runs in
its own child process: the median of ``--iterations`` steps (10 by default,
with their range) after 3 warm-up steps, with the trainer's default
``keep_freed_memory`` (:mod:`perfception.learn.allocator`) and again without
it (the same steps: ``freed_memory_returned``, and the ratio of the two
runs' medians, page faults per step in each). The same script run from another checkout
times that tree's code (``_common`` puts its own repository first), which
is how a change is reported before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from _common import emit

VOXEL = 0.02  # m
WARMUP = 3


def room():
    """A VoxelScene of the sparse_conv scene's voxels, labelled by part."""
    import numpy as np
    from sparse_conv import scene_coords

    from perfception.learn.segmentation.data import VoxelScene

    P = scene_coords()
    rng = np.random.default_rng(0)
    # Labels by height band and a coarse spatial hash: every class present, none trivial.
    labels = ((P[:, 2] // 32) * 3 + (P[:, 0] // 64) + (P[:, 1] // 96)) % 20
    rgb = rng.integers(0, 256, (len(P), 3), dtype=np.uint8)
    return VoxelScene("room", (P + 0.5) * VOXEL, VOXEL, labels=labels.astype(np.int64), rgb=rgb)


def child(threads: int, iterations: int, model: str, keep: bool) -> dict:
    import resource

    import torch

    torch.set_num_threads(threads)
    from perfception.learn.segmentation.train import SegmentConfig, SegmentTrainer

    scene = room()
    cfg = SegmentConfig(model=model, features="RGB").with_options(
        batch_size=1, steps=1000, lr=0.02, keep_freed_memory=keep
    )
    trainer = SegmentTrainer(cfg, [scene])
    for _ in range(WARMUP):  # page faults, first-touch allocations, the allocator settling: not counted
        trainer.train_step()
    times = []
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(iterations):
        t = time.perf_counter()
        trainer.train_step()
        times.append(time.perf_counter() - t)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    return {
        "threads": threads,
        "voxels": len(scene),
        "s_per_iteration": statistics.median(times),
        "s_range": [min(times), max(times)],
        "all_s": times,
        "total_s": sum(times),
        "minor_faults_per_iteration": faults / iterations,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--iterations", type=int, default=10, help="measured steps, after 3 warm-up")
    ap.add_argument("--model", default="Res16UNet34C")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--return-freed-memory", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.iterations, args.model, not args.return_freed_memory)))
        return
    result, lines = {"model": args.model}, []
    for t in args.threads:
        env = {**os.environ, "OMP_NUM_THREADS": str(t)}
        cmd = [sys.executable, __file__, "--child", str(t), "--iterations", str(args.iterations), "--model", args.model]
        runs = {}
        for mode, extra in (("kept", []), ("returned", ["--return-freed-memory"])):
            proc = subprocess.run(cmd + extra, capture_output=True, text=True, env=env)
            if proc.returncode != 0:
                sys.exit(f"error: the {t}-thread child failed:\n{proc.stderr[-2000:]}")
            runs[mode] = json.loads(proc.stdout.strip().splitlines()[-1])
        r = runs["kept"]
        r["freed_memory_returned"] = runs["returned"]
        r["freed_memory_returned_over_kept"] = runs["returned"]["s_per_iteration"] / r["s_per_iteration"]
        result[f"threads_{t}"] = r
        lines.append(
            f"{args.model}, {r['voxels']} voxels, {t} thread(s): {r['s_per_iteration']:.2f} s per iteration "
            f"({r['minor_faults_per_iteration']:.0f} page faults each; {runs['returned']['s_per_iteration']:.2f} s and "
            f"{runs['returned']['minor_faults_per_iteration']:.0f} faults with freed memory returned to the system)"
        )
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
