#!/usr/bin/env python3
"""3D semantic segmentation end to end on generated rooms, held-out mIoU.

    python bench/segment_synthetic.py [--train-rooms 10] [--test-rooms 25] [--steps 600] [--batch-size 1]
                                      [--work DIR] [--features none SH+D] [--seeds 0 1 2 3 4] [--json]

Each room (seeded generator, ScanNet layout, NYU40-labelled mesh) goes through
the whole pipeline: init from depth (96^3 grid) -> Plenoxel fit (quick preset,
800 steps) -> voxel labels from the labelled mesh within 5 cm. A Res16UNet14A
is trained on the train rooms for each feature mode (paper recipe: SGD with
momentum 0.9, cosine annealing, weight decay 1e-4, augmentation on) and
evaluated on the held-out rooms, which no training step has seen. The paper's
learning rate 0.1 is for batch 8; at batch 1 it is scaled linearly to about
0.02 (measured at batch 1, none features: running train mIoU at iteration 90
was 8.4 % with 0.1 and 11.6 % with 0.02, the loss flat at the class prior
with 0.1).

Two baselines put the scores in scale, computed on the same held-out voxels:
a uniform random classifier over the 20 classes, and the majority class of
the training labels for every voxel. Each feature mode is trained once per
training seed (``--seeds``, five by default) and reported as mean and
standard deviation over them, as the paper's tables are; with two modes the
bench answers "does the second beat the first" with "yes" only where
Welch's t-test over the seeds gives p < 0.05 (printed with t, its degrees of
freedom and p).
The held-out rooms are many enough that one room moves the figure little:
``one_room_shift`` is the largest change of a run's held-out mIoU when one
room is left out (its voxels pooled out of the confusion matrix), the mean
over the seeds; with 5 rooms it was several points.
Goal: both feature modes far above the baselines; about 25 s a room and
10 min a seed and mode on 2 CPU cores. ``--work`` keeps the fitted rooms
and finished runs, so a second run only does what is missing.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import emit
from _common import verdict as common_verdict

from perfception.dataset.labels import label_scene_file
from perfception.geometry.classes import IGNORE_LABEL, SCANNET20_NAMES
from perfception.geometry.depth_init import InitConfig, config_to_json, run_init, write_outputs
from perfception.geometry.readers import open_scene
from perfception.geometry.synthetic import RoomConfig, generate_room
from perfception.learn.segmentation.data import scene_from_fit
from perfception.learn.segmentation.metrics import confusion, scores
from perfception.learn.segmentation.train import SegmentConfig, evaluate, train_run
from perfception.radiance.presets import preset
from perfception.radiance.train.fit_job import run_fit

RESOLUTION = 96
FRAMES, WIDTH, HEIGHT = 30, 128, 96


def prepare_room(work: Path, seed: int, fit_steps: int = 800) -> tuple[Path, float]:
    """Generate, init, fit (``fit_steps``) and label one room; returns (fit
    folder, held-out PSNR). A room whose labels already exist is reused."""
    fit_dir = work / "fit" / f"room{seed}"
    if (fit_dir / "labels.npz").exists():
        return fit_dir, json.loads((fit_dir / "metrics.json").read_text())["psnr_mean"]
    scan = generate_room(
        work / "scan" / f"room{seed}", RoomConfig(seed=seed, furniture=6), frames=FRAMES, width=WIDTH, height=HEIGHT
    )
    scene = open_scene(scan)
    init_cfg = InitConfig(image_size=None, grid_resolution=RESOLUTION)
    init = run_init(scene, init_cfg, show_progress=False)
    write_outputs(work / "init" / f"room{seed}", init, config_to_json(init_cfg, scene))
    fit_cfg = preset("quick", resolution=RESOLUTION, steps=fit_steps, holdout="every:10")
    fit = run_fit(scene, fit_dir, fit_cfg, init_grid=work / "init" / f"room{seed}" / "grid.npz", show_progress=False)
    label_scene_file(fit_dir / "scene.npz", next(scan.glob("*_vh_clean_2.labels.ply")))
    return fit_dir, fit.metrics["psnr_mean"]


def baselines(train, test) -> dict:
    """mIoU of a uniform random classifier and of the training majority class."""
    c = len(SCANNET20_NAMES)
    gt = np.concatenate([s.labels for s in test])
    train_gt = np.concatenate([s.labels for s in train])
    majority = np.bincount(train_gt[train_gt != IGNORE_LABEL], minlength=c).argmax()
    rand = np.random.default_rng(0).integers(0, c, len(gt))
    return {
        "random_miou": scores(confusion(rand, gt, c), SCANNET20_NAMES)["miou"],
        "majority_miou": scores(confusion(np.full(len(gt), majority), gt, c), SCANNET20_NAMES)["miou"],
        "majority_class": SCANNET20_NAMES[majority],
    }


def one_room_shift(held_out: dict) -> float:
    """The largest change of the held-out mIoU when one room's voxels are left out."""
    names = held_out["class_names"]
    total = np.asarray(held_out["confusion"])
    base = scores(total, names)["miou"]
    return max(abs(scores(total - np.asarray(r["confusion"]), names)["miou"] - base) for r in held_out["per_scene"])


def mean_std(runs: list) -> dict:
    """Mean and sample standard deviation over the seeds of each score."""
    out = {}
    for key in ("heldout_miou", "heldout_macc", "heldout_overall_acc", "one_room_shift", "train_seconds"):
        if any(r[key] is None for r in runs):
            out[key] = out[key + "_std"] = None
            continue
        v = np.array([r[key] for r in runs], np.float64)
        out[key] = float(v.mean())
        out[key + "_std"] = float(v.std(ddof=1)) if len(v) > 1 else None
    return out


def verdict(modes: dict, a: str, b: str) -> str:
    """Does ``b`` beat ``a`` in held-out mIoU over the seeds (Welch's t-test, p < 0.05: :func:`_common.verdict`)."""
    ma, mb = modes[a], modes[b]
    text = common_verdict(
        ma["heldout_miou"],
        ma["heldout_miou_std"] or 0.0,
        mb["heldout_miou"],
        mb["heldout_miou_std"] or 0.0,
        len(ma["runs"]),
    )
    return f"{b} - {a}: {text}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-rooms", type=int, default=10)
    ap.add_argument("--test-rooms", type=int, default=25)
    ap.add_argument(
        "--steps",
        type=int,
        default=600,
        help="600 fits the 30-minute goal since the C++ sparse-conv kernel "
        "(measured: 282 s of rooms + 575 s and 617 s of training)",
    )
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--lr", type=float, default=0.02, help="0.1 x batch / 8: the paper's 0.1 is for batch 8")
    ap.add_argument("--features", nargs="+", default=["none", "SH+D"])
    ap.add_argument(
        "--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="training seeds: mean and std over them"
    )
    ap.add_argument("--work", default=None, help="keep rooms and runs here (default: a temporary folder)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="1 + 1 rooms fitted 20 steps, 2 seeds of 2 steps: a minute")
    args = ap.parse_args()
    if args.smoke:
        args.train_rooms, args.test_rooms, args.steps, args.seeds = 1, 1, 2, [0, 1]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work) if args.work else Path(tmp)
        train_seeds = list(range(10, 10 + args.train_rooms))
        test_seeds = list(range(100, 100 + args.test_rooms))
        psnr = {}
        for seed in train_seeds + test_seeds:
            _, psnr[seed] = prepare_room(work, seed, 20 if args.smoke else 800)
            print(
                f"[{time.perf_counter() - t0:6.0f} s] room {seed} ready, held-out PSNR {psnr[seed]:.1f} dB", flush=True
            )
        prep_seconds = time.perf_counter() - t0
        train = [scene_from_fit(work / "fit" / f"room{s}") for s in train_seeds]
        test = [scene_from_fit(work / "fit" / f"room{s}") for s in test_seeds]
        result = {
            "train_rooms": len(train),
            "test_rooms": len(test),
            "iterations": args.steps,
            "batch_size": args.batch_size,
            "train_voxels": int(sum(len(s) for s in train)),
            "test_voxels": int(sum(len(s) for s in test)),
            "fit_psnr_mean": float(np.mean(list(psnr.values()))),
            "prepare_seconds": prep_seconds,
            **baselines(train, test),
            "modes": {},
        }
        for mode in args.features:
            runs = []
            for seed in args.seeds:
                t = time.perf_counter()
                cfg = SegmentConfig(model="Res16UNet14A", features=mode).with_options(
                    steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=seed, checkpoint_every=10**9
                )
                run = work / "runs" / f"{mode}_seed{seed}"
                trainer = train_run(run, cfg, train, resume=(run / "checkpoint.pt").exists(), show_progress=False)
                held_out = evaluate(trainer.model.eval(), cfg, test)
                runs.append(
                    {
                        "seed": seed,
                        "heldout_miou": held_out["miou"],
                        "heldout_macc": held_out["macc"],
                        "heldout_overall_acc": held_out["overall_acc"],
                        "one_room_shift": one_room_shift(held_out) if len(test) > 1 else None,
                        "per_class_iou": {n: held_out["per_class"][n]["iou"] for n in held_out["classes_present"]},
                        "train_seconds": trainer.seconds,
                        "seconds": time.perf_counter() - t,
                    }
                )
                print(
                    f"[{time.perf_counter() - t0:6.0f} s] {mode}, seed {seed}: held-out mIoU "
                    f"{held_out['miou'] * 100:.1f}%",
                    flush=True,
                )
            result["modes"][mode] = {**mean_std(runs), "runs": runs}
        if len(args.features) == 2:
            result["verdict"] = verdict(result["modes"], *args.features)
        result["seconds"] = time.perf_counter() - t0
    lines = [
        f"segmentation on generated rooms: {result['train_rooms']} train / {result['test_rooms']} held-out rooms, "
        f"Res16UNet14A, {args.steps} steps x batch {args.batch_size}, torch threads "
        f"{torch.get_num_threads()}",
        f"  rooms: {result['train_voxels']} train / {result['test_voxels']} held-out voxels, fit PSNR "
        f"{result['fit_psnr_mean']:.1f} dB, prepared in {prep_seconds:.0f} s",
        f"  baselines on the held-out voxels: random {result['random_miou'] * 100:.1f}% mIoU, "
        f"majority class ({result['majority_class']}) {result['majority_miou'] * 100:.1f}% mIoU",
    ]
    pm = lambda m, k: f"{m[k] * 100:.1f}" + (f" +- {m[k + '_std'] * 100:.1f}" if m[k + "_std"] is not None else "")
    for mode, m in result["modes"].items():
        ratio = m["heldout_miou"] / max(result["majority_miou"], result["random_miou"])
        lines.append(
            f"  features {mode:5s} ({len(m['runs'])} seeds): held-out mIoU {pm(m, 'heldout_miou')}%, mAcc "
            f"{pm(m, 'heldout_macc')}%, "
            f"overall acc {pm(m, 'heldout_overall_acc')}% ({ratio:.1f}x the best baseline), trained in "
            f"{m['train_seconds']:.0f} s a seed"
        )
        if m["one_room_shift"] is not None:
            lines.append(
                f"    one held-out room left out moves a run's mIoU by at most {m['one_room_shift'] * 100:.1f} points "
                "(mean over seeds)"
            )
    if "verdict" in result:
        lines.append(f"  does {args.features[1]} beat {args.features[0]}? {result['verdict']}")
    lines.append(f"  total {result['seconds'] / 60:.1f} min")
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
