#!/usr/bin/env python3
"""Memory-bounded segmentation training: peak memory and step rate of
``apps/segment.py train`` on datasets of 20 and 200 generated rooms.

    python bench/segment_loading.py [--scenes 20 200] [--steps 12] [--repeats 5] [--json]

Each room is a labelled cloud (floor, walls and a few boxes, NYU40 ids,
100,000 points, ``.npz``), voxelised at 3 cm. Each run trains
``--steps`` steps at batch 2 (features ``none``) with ``--workers 1`` and a
``--cache-gb`` budget, in a child process; its peak memory is the largest
sum of the resident sizes of the program and its worker processes, sampled
every 0.1 s from /proc, and its rate the median seconds per step that the
run logged (5 steps after 3 warm-up, :mod:`perfception.learn.training`).
The two sizes run interleaved, ``--repeats`` times each, on the same cores;
medians are reported with their range, and the ratios of the larger
dataset to the smaller are taken run pair by run pair. Eager loading (every scene read
before the first step, as the program did before) would hold all the
scenes; the figure for that is each dataset's total voxel bytes, given
beside.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import REPO, emit
from _timing import spread

POINTS = 100_000
VOXEL = 0.03  #: metres
WALL, FLOOR, CHAIR, TABLE = 1, 2, 5, 7  # NYU40 ids


def room(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 4 x 2.5 m room's surface points and their NYU40 labels."""
    n = POINTS // 4
    floor = np.c_[rng.uniform(0, 4, (n, 2)), np.zeros(n)]
    walls = np.c_[rng.uniform(0, 4, n), np.zeros(n), rng.uniform(0, 2.5, n)]
    walls[n // 2 :, [0, 1]] = walls[n // 2 :, [1, 0]]
    boxes, labels = [], []
    for _ in range(4):
        lo = np.r_[rng.uniform(0.3, 3.2, 2), 0.0]
        size = np.r_[rng.uniform(0.4, 0.8, 2), rng.uniform(0.4, 1.0)]
        boxes.append(lo + rng.uniform(0, 1, (n // 2, 3)) * size)
        labels.append(np.full(n // 2, CHAIR if size[2] < 0.7 else TABLE))
    pts = np.concatenate([floor, walls, *boxes])
    lab = np.concatenate([np.full(n, FLOOR), np.full(n, WALL), *labels])
    return pts, lab


def make_dataset(root: Path, count: int, seed: int) -> int:
    """``count`` rooms as labelled clouds under ``root``; the bytes their voxels hold when all loaded."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    total = 0
    for i in range(count):
        pts, lab = room(rng)
        np.savez(root / f"room{i:04d}_labels.npz", points=pts, labels=lab)
        voxels = len(np.unique(np.floor(pts / VOXEL).astype(np.int64), axis=0))
        total += voxels * (3 * 8 + 8)  # centres (float64) and labels (int64), as VoxelScene holds them
    return total


def tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and its descendants."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            pages = int((d / "statm").read_text().split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
        rss[int(d.name)] = pages * os.sysconf("SC_PAGE_SIZE")
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo += children.get(p, [])
    return total


def run(dataset: Path, out: Path, steps: int, workers: int, cache_gb: float) -> dict:
    cmd = [sys.executable, str(REPO / "apps" / "segment.py"), "train", str(dataset), "--out", str(out)]
    cmd += f"--features none --voxel-size {VOXEL} --steps {steps} --batch-size 2 --split all --quiet".split()
    cmd += ["--workers", str(workers), "--cache-gb", str(cache_gb), "--checkpoint-every", str(steps)]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, tree_rss(proc.pid))
        time.sleep(0.1)
    err = proc.stderr.read()
    if proc.returncode != 0:
        raise SystemExit(f"segment.py train failed ({proc.returncode}): {err[-2000:]}")
    log = [json.loads(x) for x in (out / "train_log.jsonl").read_text().splitlines()]
    per_step = next(e["seconds_per_step"] for e in log if "seconds_per_step" in e)
    return {"peak_mib": peak / 2**20, "seconds_per_step": per_step, "wall_s": time.perf_counter() - start}


def _range(s: dict, fmt: str) -> str:
    return f"{fmt.format(s['median'])} ({fmt.format(s['range'][0])}-{fmt.format(s['range'][1])})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, nargs="+", default=[20, 200])
    ap.add_argument("--steps", type=int, default=12, help="steps per run (the rate is taken over steps 4-8)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--cache-gb", type=float, default=0.05)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="segment_loading_"))
    sizes = {n: make_dataset(tmp / f"ds{n}", n, seed=n) for n in args.scenes}
    runs: dict[int, list[dict]] = {n: [] for n in args.scenes}
    for r in range(args.repeats):
        for n in args.scenes:  # interleaved: the sizes see the same machine
            runs[n].append(run(tmp / f"ds{n}", tmp / f"run{n}_{r}", args.steps, args.workers, args.cache_gb))
    result: dict = {"steps": args.steps, "workers": args.workers, "cache_gb": args.cache_gb, "scenes": {}}
    lines = [f"segment.py train, {args.steps} steps at batch 2, --workers {args.workers} --cache-gb {args.cache_gb}:"]
    for n in args.scenes:
        peaks = [x["peak_mib"] for x in runs[n]]
        rates = [1.0 / x["seconds_per_step"] for x in runs[n]]
        result["scenes"][str(n)] = {
            "peak_mib": spread(peaks),
            "steps_per_second": spread(rates),
            "all_voxels_mib": round(sizes[n] / 2**20, 1),
        }
        s = result["scenes"][str(n)]
        lines.append(
            f"  {n:4d} scenes: peak {_range(s['peak_mib'], '{:.0f}')} MiB, "
            f"{_range(s['steps_per_second'], '{:.2f}')} steps/s; all their voxels: {s['all_voxels_mib']:.0f} MiB"
        )
    if len(args.scenes) == 2:
        small, large = (runs[n] for n in args.scenes)
        result["peak_ratio"] = spread([b["peak_mib"] / a["peak_mib"] for a, b in zip(small, large, strict=True)])
        result["rate_ratio"] = spread(
            [a["seconds_per_step"] / b["seconds_per_step"] for a, b in zip(small, large, strict=True)]
        )
        lines.append(
            f"  {args.scenes[1]} / {args.scenes[0]} scenes: peak x{_range(result['peak_ratio'], '{:.2f}')}, "
            f"rate x{_range(result['rate_ratio'], '{:.2f}')}"
        )
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
