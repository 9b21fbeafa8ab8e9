#!/usr/bin/env python3
"""The paper's classification claims on a generated object dataset with a
background bias built in.

    python bench/classify_synthetic.py [--json] [--keep DIR] [--per-class N] [--seeds 0 1 2 3 4]

Five classes (the shape families table, snowman, tower, mug, lamp of
``perfception.geometry.synthetic``), each object inside one of five textured
environments (a dome with pillars). Training split: each class in "its" environment
80 % of the time (else another); test split: every scene in an environment
other than its class's, so a classifier that learned the background fails.
Each scene: 40 views at 64x64, fitted with the object recipe (object-quick,
the background model, 400 steps, 32^3 -> 64^3) by the dataset builder on 2
workers, then 20 random-pose renders (fg/bg/mask layers) at 64 px. Two
changes to object-quick make 400 steps enough to separate object and
environment: a tighter cube (margin 0.6 of the narrowest view instead of
1.5) and the first 150 steps fitting the background alone; with
object-quick as it is, the grid took the whole environment in (its fg
layer was the room) and every 2D classifier learned the backgrounds.
At this size the fitted density is still a fog around the object rather
than its shape (a table's top and legs appear only with a 256-row
background and 1,000 steps), which is what holds the 3D figures near
chance; the 2D claim needs only the fg/bg separation.

Then, in one run: 3D classification (ResNet14 on the voxels, every 2nd
coordinate) with features ``none`` and ``SH+D``; 2D classification
(resnet18 at 64x64) on the renders with background augmentation p = 0,
0.5 and 1, tested on the held-out scenes' renders (and, for each p, on
their original photos). Chance is 1/5. Every training runs once per seed
(``--seeds``, five by default) and each figure is the mean with its standard
deviation over them (``..._std``), as the paper's tables give them; 34 scenes
per class hold out 10 each, so one of the 50 test scenes moves a figure by
2 %. The two questions get "yes" only where Welch's t-test over the seeds
gives p < 0.05 (``verdicts``, with t, its degrees of freedom and p): does
SH+D beat none in 3D, does background augmentation help 2D. About 170 fits
and 25 trainings. JSON keys: ``chance``,
``seconds``, ``seconds_parts``, ``3d.none.acc1`` ... ``2d.p1.acc1``,
``2d.pP.photos.acc1`` (each with ``_std``), ``runs``, ``verdicts``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import REPO, emit
from _common import verdict as common_verdict

from perfception.geometry.synthetic import ObjectConfig, generate_object

CLASSES = ("table", "snowman", "tower", "mug", "lamp")
BUILD = [
    *(
        "--workers 2 --quiet --min-psnr 10 --min-frames 8 --nerf-preset object-quick "
        "--fit.steps 400 --fit.resolution 32 --fit.upsample-steps 200 --fit.image-size "
        "native --fit.holdout every:8 --fit.checkpoint-every 200 --fit.object-margin 0.6 "
        "--fit.foreground-delay-steps 150 --random-poses 20 --poses.longest-side 64 "
        "--poses.max-translation 1"
    ).split(),
]


#: --smoke: fits and renders cut to seconds (later flags win)
SMOKE_BUILD = (
    "--fit.steps 20 --fit.upsample-steps 10 --fit.checkpoint-every 10 --fit.foreground-delay-steps 5 "
    "--random-poses 2 --fit.resolution 16"
).split()


def make_dataset(root: Path, per_class: int, seed: int = 0, views: int = 40) -> Path:
    """Captures and a manifest whose splits carry the background bias."""
    rng = np.random.default_rng(seed)
    n_env = len(CLASSES)
    n_test = max(1, per_class * 3 // 10)
    n_val = 1
    rows = ["id,path,kind,label,split"]
    k = 0
    for c, name in enumerate(CLASSES):
        for i in range(per_class):
            split = "test" if i < n_test else "val" if i < n_test + n_val else "train"
            if split == "test":
                env = int((c + 1 + rng.integers(0, n_env - 1)) % n_env)  # never the class's own
            else:
                env = c if rng.uniform() < 0.8 else int((c + 1 + rng.integers(0, n_env - 1)) % n_env)
            sid = f"{name}{i:02d}_env{env}"
            cfg = ObjectConfig(seed=1000 + k, family=name, environment=True, environment_seed=env)
            generate_object(root / sid, cfg, views=views, width=64, height=64, distance=2.6)
            rows.append(f"{sid},{sid},nerf,{name},{split}")
            k += 1
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    return root / "manifest.csv"


def app(*args) -> float:
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, *map(str, args)], check=True, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    return time.perf_counter() - t


def verdict(result: dict, a: str, b: str, n: int) -> str:
    """Does score ``b`` beat ``a`` over ``n`` seeds (Welch's t-test, p < 0.05: :func:`_common.verdict`)."""
    return common_verdict(result[a], result[a + "_std"] or 0.0, result[b], result[b + "_std"] or 0.0, n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", default=None, help="keep the captures, dataset and runs in this folder")
    ap.add_argument(
        "--per-class",
        type=int,
        default=34,
        help="scenes per class (default 34: 10 test each, so one of the 50 test scenes is 2 %%; 10 gives 3 test each)",
    )
    ap.add_argument("--iterations-3d", type=int, default=300)
    ap.add_argument("--iterations-2d", type=int, default=300)
    ap.add_argument(
        "--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="training seeds: mean and std over them"
    )
    ap.add_argument("--smoke", action="store_true", help="3 scenes a class, 20-step fits, 2 seeds of 2 steps: minutes")
    args = ap.parse_args()
    if args.smoke:
        args.per_class, args.iterations_3d, args.iterations_2d, args.seeds = 3, 2, 2, [0, 1]
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="perfception_classify_"))
    start = time.perf_counter()
    parts: dict = {}
    t = time.perf_counter()
    manifest = make_dataset(root / "captures", args.per_class, views=24 if args.smoke else 40)
    build = [*BUILD, *(SMOKE_BUILD if args.smoke else ())]
    parts["generate"] = time.perf_counter() - t
    ds = root / "dataset"
    parts["build"] = app(REPO / "apps" / "build_dataset.py", "--manifest", manifest, "--out", ds, *build)
    index = json.loads((ds / "dataset.json").read_text())
    result: dict = {"chance": 1 / len(CLASSES), "scenes": len(index["scenes"]), "excluded": index["excluded"]}
    stats = json.loads((ds / "stats.json").read_text())["all"]
    result["psnr_mean"] = stats["psnr_mean"]
    runs: dict = {}
    classify = REPO / "apps" / "classify.py"
    for seed in args.seeds:
        for feats in ("none", "SH+D"):
            run = root / f"run3d_{feats}_seed{seed}"
            shutil.rmtree(run, ignore_errors=True)
            flags = f"--task 3d --features {feats} --stride 2 --steps {args.iterations_3d} --batch-size 8 --seed {seed}"
            parts[f"3d.{feats}"] = parts.get(f"3d.{feats}", 0.0) + app(
                classify, "train", ds, "--out", run, *flags.split(), "--quiet"
            )
            app(classify, "eval", run, ds, "--split", "test", "--quiet")  # train scored val; test once, here
            m = json.loads((run / "metrics_test_renders.json").read_text())
            runs.setdefault(f"3d.{feats}", []).append({"seed": seed, "acc1": m["acc1"], "acc5": m["acc5"]})
        for p in ("0", "0.5", "1"):
            run = root / f"run2d_p{p}_seed{seed}"
            shutil.rmtree(run, ignore_errors=True)
            t = time.perf_counter()
            flags = f"--task 2d --bg-aug {p} --steps {args.iterations_2d} --batch-size 32 --lr 0.05 --seed {seed}"
            app(classify, "train", ds, "--out", run, *flags.split(), "--quiet")
            app(classify, "eval", run, ds, "--split", "test", "--quiet")
            m = json.loads((run / "metrics_test_renders.json").read_text())
            app(classify, "eval", run, ds, "--split", "test", "--on", "photos", "--quiet")
            parts[f"2d.p{p}"] = parts.get(f"2d.p{p}", 0.0) + time.perf_counter() - t
            photos = json.loads((run / "metrics_test_photos.json").read_text())["acc1"]
            runs.setdefault(f"2d.p{p}", []).append(
                {"seed": seed, "acc1": m["acc1"], "acc5": m["acc5"], "photos.acc1": photos}
            )
    for name, rs in runs.items():
        for key in rs[0]:
            if key != "seed":
                v = np.array([r[key] for r in rs], np.float64)
                result[f"{name}.{key}"] = float(v.mean())
                result[f"{name}.{key}_std"] = float(v.std(ddof=1)) if len(v) > 1 else None
    result["runs"] = runs
    result["test_scenes"] = sum(1 for s in index["scenes"] if s.get("split") == "test")
    result["verdicts"] = {
        "3D: does SH+D beat none": verdict(result, "3d.none.acc1", "3d.SH+D.acc1", len(args.seeds)),
        "2D: does background augmentation p=0.5 beat p=0": verdict(
            result, "2d.p0.acc1", "2d.p0.5.acc1", len(args.seeds)
        ),
        "2D: does p=1 beat p=0": verdict(result, "2d.p0.acc1", "2d.p1.acc1", len(args.seeds)),
    }
    result["seconds"] = time.perf_counter() - start
    result["seconds_parts"] = parts
    pm = lambda k: (
        f"{result[k] * 100:.1f}" + (f" +- {result[k + '_std'] * 100:.1f}" if result[k + "_std"] is not None else "")
    )
    lines = [
        f"{result['scenes']} scenes of {len(CLASSES)} classes, {result['test_scenes']} held out (chance "
        f"{result['chance'] * 100:.0f} %), held-out PSNR {result['psnr_mean']:.2f} dB; built in {parts['build']:.0f} s",
        f"mean +- std over {len(args.seeds)} training seeds",
        f"3D Acc@1/Acc@5: none {pm('3d.none.acc1')} / {pm('3d.none.acc5')} %, SH+D {pm('3d.SH+D.acc1')} / "
        f"{pm('3d.SH+D.acc5')} %",
        "2D Acc@1 on the shuffled test renders (photos): "
        + ", ".join(f"p={p} {pm(f'2d.p{p}.acc1')} % ({pm(f'2d.p{p}.photos.acc1')} %)" for p in ("0", "0.5", "1")),
        *(f"{q}? {a}" for q, a in result["verdicts"].items()),
        f"total {result['seconds']:.0f} s: " + ", ".join(f"{k} {v:.0f} s" for k, v in parts.items()),
    ]
    emit(result, args.json, lines)
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
