#!/usr/bin/env python3
"""Segmentation as a user runs it on a dataset with splits: ``apps/segment.py
train`` on the train split of generated rooms, ``eval`` on the val split,
mIoU and IoU per class.

    python bench/segment_split.py [--rooms 30] [--steps 300] [--smoke] [--json]

The dataset is ``--rooms`` labelled clouds (``bench/segment_loading.py``'s
4 x 4 x 2.5 m rooms: floor, walls and 4 boxes that are chairs when under
0.7 m and tables otherwise, NYU40 ids, 100,000 points), with no split
file, so the programs split it themselves: the seeded 80/10/10 hash split
of :mod:`perfception.dataset.splits` (30 rooms: 24 / 3 / 3 as it falls).
``train`` (defaults: the train split) runs Res16UNet14A at 5 cm, features
``none`` (the clouds have no colour: geometry alone), batch 2, with 1
DataLoader worker; ``eval`` (default: the val split, which it checks holds
no training room) writes the scores. The test split is not scored: nothing
here chooses a setting. The baseline is the val split's majority class
for every val voxel, scored the same way. ``--smoke`` is a toy size the test
suite runs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, emit
from segment_loading import make_dataset


def app(*argv) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, str(REPO / "apps" / "segment.py"), *map(str, argv)], capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise SystemExit(f"segment.py {argv[0]} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def majority_miou(m: dict) -> float:
    """mIoU (over the classes present) of predicting the val split's most frequent class for every voxel."""
    import numpy as np

    cm = np.asarray(m["confusion"], np.float64)
    counts = cm.sum(1)  # rows: the true class
    present = [m["class_names"].index(n) for n in m["classes_present"]]
    top = int(np.argmax(counts))
    return float(counts[top] / counts.sum() / len(present))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=30)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--smoke", action="store_true", help="a toy size, in seconds")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.smoke:
        args.rooms, args.steps, args.voxel = 10, 2, 0.25
    tmp = Path(tempfile.mkdtemp(prefix="segment_split_"))
    t0 = time.perf_counter()
    ds, run = tmp / "rooms", tmp / "run"
    make_dataset(ds, args.rooms, seed=1)
    common = ["--voxel-size", args.voxel, "--features", "none"]
    app("train", ds, "--out", run, *common, "--steps", args.steps, "--batch-size", 2, "--workers", 1, "--quiet")
    train_seconds = time.perf_counter() - t0
    app("eval", run, ds, "--quiet")
    m = json.loads((run / "metrics.json").read_text())
    config = json.loads((run / "config.json").read_text())
    splits = config["splits"]
    result = {
        "rooms": args.rooms,
        "steps": args.steps,
        "voxel_m": args.voxel,
        "split_sizes": {k: len(v) for k, v in splits["splits"].items()},
        "val_rooms": splits["splits"]["val"],
        "splits_source": m["splits_source"],
        "val_miou": m["miou"],
        "val_macc": m["macc"],
        "val_per_class_iou": {n: m["per_class"][n]["iou"] for n in m["classes_present"]},
        "majority_miou": majority_miou(m),
        "train_seconds": train_seconds,
        "seconds": time.perf_counter() - t0,
    }
    sizes = result["split_sizes"]
    lines = [
        f"segment.py train / eval on {args.rooms} generated rooms ({result['splits_source']}: "
        + ", ".join(f"{k} {v}" for k, v in sizes.items())
        + f"), Res16UNet14A at {args.voxel * 100:.0f} cm, features none, {args.steps} steps at batch 2:",
        f"  val split: mIoU {m['miou'] * 100:.1f}%, mAcc {m['macc'] * 100:.1f}%; per class "
        + ", ".join(f"{n} {v * 100:.1f}%" for n, v in result["val_per_class_iou"].items())
        + f"; the majority class everywhere: {result['majority_miou'] * 100:.1f}% mIoU",
        f"  trained in {train_seconds:.0f} s, {result['seconds']:.0f} s in all",
    ]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
