#!/usr/bin/env python3
"""Training at scale on this machine: segmentation throughput at 1 and 2
threads and at 2 ranks of 1 thread, and what each task's ``--preset paper``
schedule would take here.

    python bench/train_scale.py [--steps 10] [--repeats 3] [--voxel 0.05] [--smoke] [--json]

**Throughput.** The segmentation training step (``SegmentTrainer``: the
batch drawn from the step, augmentation, voxelisation, a Res16UNet14A
forward and backward, cross-entropy, SGD) at batch 2 of generated rooms
(``bench/segment_loading.py``'s 4 x 4 x 2.5 m rooms, voxelised at
``--voxel``), features ``none``, the same rooms and steps three ways, each
in a fresh child process on the same cores:

* 1 thread;
* 2 threads;
* 2 ranks of 1 thread each (``torchrun --nproc-per-node 2``, gloo; each
  rank takes one room of the batch, gradients and batch-norm statistics
  all-reduced).

Each run times 3 warm-up steps (not counted: page faults and first-touch
allocations) and then ``--steps`` steps; a step's rate is the batch's voxels
(both ranks') over its seconds (rank 0's, which waits for the all-reduce),
and a run's figure the median over its measured steps. The three ways run
interleaved ``--repeats`` times; each is reported as the median over its
runs with their range, and each ratio against 1 thread as the median of the
per-repeat ratios with their range.

**Projected paper schedules.** For each task the step its ``--preset
paper`` takes (the paper's batch size and schedule, our default network)
on bench-sized inputs, timed as above (3 warm-up steps, then ``--steps``,
median with range, 2 threads), times the paper's steps:

* segmentation: batch 8 of the rooms above, Res16UNet14A, 60,000 steps;
* 3D classification: batch 16 of generated objects on a 128^3 grid (a
  shell, the stride-2 grid of the paper's 256^3; features SH+D),
  ResNet14, 100,000 steps;
* 2D classification: batch 64 of 64 px crops, resnet18, 500 epochs of
  PeRFception-CO3D's training renders (80 % of 18,619 scenes x 50 poses:
  744,760 images, 11,637 steps an epoch).

The inputs are smaller than the releases' (a ScanNet room at 2 cm is about
5 x the voxels of these rooms at 5 cm), so the projections are lower bounds
for the released data; the per-step seconds are what to scale.
``--smoke`` runs every part at a toy size (the test suite runs it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import REPO, emit

WARMUP = 3
#: PeRFception-CO3D: 18,619 scenes x 50 random poses, 80 % of them training
CO3D_TRAIN_IMAGES = round(0.8 * 18_619) * 50
WAYS = ("1 thread", "2 threads", "2 ranks x 1 thread")


def rooms(count: int, voxel: float, seed: int = 0) -> list:
    """``count`` generated rooms as labelled VoxelScenes at ``voxel`` metres."""
    from segment_loading import room

    from perfception.learn.segmentation.data import VoxelScene

    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        pts, lab = room(rng)
        q, first = np.unique(np.floor(pts / voxel).astype(np.int64), axis=0, return_index=True)
        out.append(VoxelScene(f"room{i}", (q + 0.5) * voxel, voxel, labels=(lab[first] % 20).astype(np.int64)))
    return out


def objects(count: int, resolution: int, seed: int = 0) -> list:
    """``count`` generated object scenes (a ball or box shell two voxels thick on a ``resolution``^3 grid)."""
    from perfception.learn.segmentation.data import VoxelScene

    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(resolution)] * 3, indexing="ij"), -1).reshape(-1, 3)
    u = (g + 0.5) / resolution * 2 - 1
    out = []
    for i in range(count):
        r = rng.uniform(0.5, 0.8)
        d = np.linalg.norm(u, axis=1) if i % 2 == 0 else np.abs(u).max(1)
        keep = np.abs(d - r) < 2.0 / resolution
        n = int(keep.sum())
        sh = rng.normal(0, 0.1, (n, 27)).astype(np.float32)
        out.append(VoxelScene(f"obj{i}", g[keep].astype(np.float64), 1.0, None, np.full(n, 5.0, np.float32), sh))
    return out


def timed(trainer, steps: int, voxels_of) -> dict:
    """Seconds and voxels of each of ``steps`` steps after :data:`WARMUP`."""
    secs, vox = [], []
    for k in range(WARMUP + steps):
        t = time.perf_counter()
        trainer.advance()
        dt = time.perf_counter() - t
        if k >= WARMUP:
            secs.append(dt)
            vox.append(voxels_of(trainer.step - 1))
    rates = [v / s for v, s in zip(vox, secs)]
    return {
        "seconds_per_step": statistics.median(secs),
        "seconds_range": [min(secs), max(secs)],
        "voxels_per_second": statistics.median(rates),
        "voxels_per_step": statistics.median(vox),
    }


def segment_child(threads: int, batch: int, steps: int, voxel: float, scenes: int) -> dict:
    """One throughput run in this process (under torchrun: this rank's part)."""
    import torch

    torch.set_num_threads(threads)
    from perfception.learn.distributed import from_env
    from perfception.learn.segmentation.train import SegmentConfig, SegmentTrainer

    ranks = from_env("cpu")
    cfg = SegmentConfig(model="Res16UNet14A", features="none").with_options(
        steps=WARMUP + steps, batch_size=batch, checkpoint_every=10**9
    )
    trainer = SegmentTrainer(cfg, rooms(scenes, voxel), ranks)
    counts: dict = {}
    make = trainer.batch_arrays

    def counted(step):
        b = make(step)
        counts[step] = len(b.coords)
        return b

    trainer.batch_arrays = counted  # the batches' voxels, as the step makes them

    def voxels(step: int) -> float:
        return float(ranks.all_sum(torch.tensor(float(counts[step]))))

    out = timed(trainer, steps, voxels)
    return {**out, "ranks": ranks.world, "threads": torch.get_num_threads()}


def classify_child(task: str, steps: int, resolution: int, image_size: int) -> dict:
    import torch

    torch.set_num_threads(2)
    from perfception.learn.classification import ClassifierTrainer, ClassifyConfig, Sample
    from perfception.learn.classification.samples import ImageView
    from perfception.learn.presets import PAPER

    names = tuple(f"class{i}" for i in range(10))
    if task == "3d":
        samples = [Sample(s.name, i % 10, voxels=s) for i, s in enumerate(objects(8, resolution))]
    else:
        rng = np.random.default_rng(0)
        samples = [
            Sample(f"s{i}", i % 10, views=[ImageView(rng.uniform(0, 1, (96, 96, 3)).astype(np.float32))])
            for i in range(20)
        ]
    paper = PAPER[f"classify-{task}"]
    cfg = ClassifyConfig(task=task, features="SH+D", image_size=image_size, class_names=names)
    from dataclasses import replace

    cfg = replace(cfg, optim=replace(paper, steps=WARMUP + steps)).with_options(checkpoint_every=10**9)
    trainer = ClassifierTrainer(cfg, samples)
    # the rate is in samples (scenes or images) per second
    return {**timed(trainer, steps, lambda step: float(cfg.optim.batch_size)), "task": task}


def _child_command(args, way: str, out: Path, batch: int) -> list:
    base = [str(REPO / "bench" / "train_scale.py"), "--child", "segment", "--out", str(out)]
    base += ["--steps", str(args.steps), "--voxel", str(args.voxel), "--rooms", str(args.rooms), "--batch", str(batch)]
    if way == "2 ranks x 1 thread":
        return [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            *base,
            "--threads",
            "1",
        ]
    return [sys.executable, *base, "--threads", "1" if way == "1 thread" else "2"]


def _run(cmd: list, out: Path, threads: int = 2) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(out.read_text())


def spread(values: list) -> dict:
    return {"median": statistics.median(values), "range": [min(values), max(values)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="measured steps per run, after 3 warm-up")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--rooms", type=int, default=8)
    ap.add_argument("--smoke", action="store_true", help="every part at a toy size, in seconds")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", choices=("segment", "classify-3d", "classify-2d"), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=2, help=argparse.SUPPRESS)
    ap.add_argument("--batch", type=int, default=2, help=argparse.SUPPRESS)
    ap.add_argument("--resolution", type=int, default=128, help=argparse.SUPPRESS)
    ap.add_argument("--image-size", type=int, default=64, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        if args.child == "segment":
            res = segment_child(args.threads, args.batch, args.steps, args.voxel, args.rooms)
        else:
            res = classify_child(args.child.split("-")[1], args.steps, args.resolution, args.image_size)
        if int(os.environ.get("RANK", "0")) == 0:
            Path(args.out).write_text(json.dumps(res))
        return
    if args.smoke:
        args.steps, args.repeats, args.voxel, args.rooms = 1, 1, 0.25, 2
    from perfception.learn.presets import PAPER, paper_2d_steps

    tmp = Path(tempfile.mkdtemp(prefix="train_scale_"))
    t0 = time.perf_counter()
    runs: dict = {w: [] for w in WAYS}
    for r in range(args.repeats):
        for w in WAYS:  # interleaved: each way sees the same machine
            out = tmp / f"seg_{r}_{WAYS.index(w)}.json"
            runs[w].append(_run(_child_command(args, w, out, 2), out, 2 if w == "2 threads" else 1))
    result: dict = {"steps": args.steps, "warmup": WARMUP, "repeats": args.repeats, "voxel_m": args.voxel, "ways": {}}
    for w in WAYS:
        rates = [x["voxels_per_second"] for x in runs[w]]
        result["ways"][w] = {
            "voxels_per_second": spread(rates),
            "seconds_per_step": spread([x["seconds_per_step"] for x in runs[w]]),
            "voxels_per_step": runs[w][0]["voxels_per_step"],
        }
        if w != WAYS[0]:
            ratios = [x["voxels_per_second"] / b["voxels_per_second"] for x, b in zip(runs[w], runs[WAYS[0]])]
            result["ways"][w]["vs_1_thread"] = spread(ratios)
    # the paper's schedules, at their batch sizes
    small = args.smoke
    projected = {}
    seg_out = tmp / "paper_segment.json"
    cmd = _child_command(args, "2 threads", seg_out, 2 if small else PAPER["segment"].batch_size)
    projected["segment"] = {"run": _run(cmd, seg_out), "steps": PAPER["segment"].steps}
    for task in ("3d", "2d"):
        out = tmp / f"paper_{task}.json"
        cmd = [sys.executable, str(REPO / "bench" / "train_scale.py"), "--child", f"classify-{task}", "--out", str(out)]
        cmd += [
            "--steps",
            str(args.steps),
            "--resolution",
            "16" if small else "128",
            "--image-size",
            "32" if small else "64",
        ]
        steps = PAPER["classify-3d"].steps if task == "3d" else paper_2d_steps(CO3D_TRAIN_IMAGES)
        projected[f"classify-{task}"] = {"run": _run(cmd, out), "steps": steps}
    for p in projected.values():
        p["seconds_per_step"] = p["run"]["seconds_per_step"]
        p["seconds_range"] = p["run"]["seconds_range"]
        p["projected_hours"] = p["seconds_per_step"] * p["steps"] / 3600
        p["projected_days"] = p["projected_hours"] / 24
    result["paper"] = projected
    result["seconds"] = time.perf_counter() - t0
    lines = [
        f"segmentation training, Res16UNet14A, batch 2 of generated rooms at {args.voxel * 100:.0f} cm "
        f"(median of {args.steps} steps after {WARMUP} warm-up; {args.repeats} interleaved runs each):"
    ]
    for w in WAYS:
        x = result["ways"][w]
        v = x["voxels_per_second"]
        line = (
            f"  {w:20s} {v['median']:9,.0f} voxels/s (range {v['range'][0]:,.0f}-{v['range'][1]:,.0f}), "
            f"{x['seconds_per_step']['median']:.2f} s/step"
        )
        if "vs_1_thread" in x:
            q = x["vs_1_thread"]
            line += f"; x{q['median']:.2f} the 1-thread rate (range {q['range'][0]:.2f}-{q['range'][1]:.2f})"
        lines.append(line)
    lines.append("the paper's schedules (--preset paper) at this machine's measured step, 2 threads:")
    for task, p in projected.items():
        lines.append(
            f"  {task:12s} {p['steps']:>10,} steps x {p['seconds_per_step']:.2f} s/step (range "
            f"{p['seconds_range'][0]:.2f}-{p['seconds_range'][1]:.2f}) = {p['projected_days']:,.1f} days"
        )
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
