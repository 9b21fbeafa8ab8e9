"""Classify fitted object scenes: 3D on their voxels, 2D on their renders (with background augmentation).

    python apps/classify.py train DATASET --out RUN [--task 3d|2d] [--model M] [--features none|D|SH|SH+D]
                                  [--bg-aug P] [--steps N] [--train-on renders|photos] [--resume] [--preset paper]
    python apps/classify.py eval RUN DATASET [--split val|test] [--on renders|photos] [--out metrics.json]
    python apps/classify.py predict RUN INPUT --out predictions.json
    python apps/classify.py explain RUN IMAGES --out DIR
    python apps/classify.py prepare DATASET [--views N] [--engine local|ray --workers W] [--cache DIR]

DATASET is a folder built by apps/build_dataset.py (the scenes' labels and
random-pose renders), or a folder of scene folders with a labels.csv of
scene,label rows. The splits (80/10/10 per class, or the manifest's) are
written once to DATASET/splits.json and shared by every run. train ends by
evaluating the val split: RUN/metrics.json (acc1, acc5, per-class
accuracy, confusion matrix) and RUN/confusion.png; score test once with
eval --split test. predict takes a scene file or folder (3d, or 2d on its
renders), an image, or a folder of images, and writes the top-5 classes
with scores of each; explain writes GradCAM++ heat maps of a 2D run.
prepare renders each scene's random poses (the paper's Algorithm 1, between
the scene's own cameras) with fg/bg/mask layers into its poses/ folder
once, for 2D training on a release (which ships scenes, not images):
resumable, on the builder's engines.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from perfception.cli import ConfigOptions, add_loading_arguments, run_app, train_eval_predict
from perfception.dataset.engine import EngineConfig
from perfception.dataset.renders import is_prepared, prepare_renders
from perfception.dataset.splits import ALL, SPLITS, add_split_arguments, refuse_training_scenes
from perfception.errors import InputError
from perfception.geometry.poses import RandomPoseConfig
from perfception.io import copy_file, savez_atomic, write_image, write_json_atomic
from perfception.learn.augment import center_crop
from perfception.learn.classification import (
    ClassifyConfig,
    Sample,
    confusion_png,
    evaluate,
    lazy_samples,
    load_model,
    object_voxels,
    open_classification,
    sample_scores,
    top5,
    train_run,
)
from perfception.learn.classification.explain import default_layer, gradcam_plus_plus, overlay
from perfception.learn.classification.samples import read_rgb, render_views, to_tensor
from perfception.learn.config import SHORT_FLAGS
from perfception.learn.distributed import from_env, rank_device
from perfception.learn.models import parameter_count
from perfception.learn.presets import PAPER, add_preset_argument, paper_2d_steps
from perfception.learn.training import trained_scenes
from perfception.run.folder import claim, claim_file, stamp

CLASSIFY = ConfigOptions(
    ClassifyConfig, exclude=("class_names", "augment3d.elastic"), title="training options", short=SHORT_FLAGS
)
ENGINE = ConfigOptions(EngineConfig, title="engine (where the scenes render: as apps/build_dataset.py)")
POSES = ConfigOptions(RandomPoseConfig, title="random poses (the paper's Algorithm 1)", flags={"count": "--views"})
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def cmd_train(args) -> int:
    cfg = CLASSIFY.build(args, ClassifyConfig())
    if args.preset == "paper":  # the paper's schedule for the task; options given still override it
        cfg = CLASSIFY.build(args, replace(ClassifyConfig(), optim=PAPER[f"classify-{cfg.task}"]))
    ranks = from_env(cfg.run.device)  # several under torchrun (perfception/learn/distributed.py)
    cfg = replace(cfg, run=replace(cfg.run, device=rank_device(cfg.run.device, ranks)))
    if ranks.main:  # before the dataset's splits are written: a refusal changes nothing
        claim(args.out, "classify train", (args.dataset,))
        cset = open_classification(args.dataset, cfg.run.seed, cache=args.cache, user_splits=args.split_file)
    ranks.barrier()  # the splits are made once, by rank 0, before the others read them
    if not ranks.main:
        cset = open_classification(args.dataset, cfg.run.seed, cache=args.cache, user_splits=args.split_file)
    cfg = replace(cfg, class_names=cset.class_names)
    _check_split_classes(cset, args.split)
    # read as batches need them, within --cache-gb (perfception/learn/loading.py)
    train = lazy_samples(cset, args.split, cfg, args.train_on, int(args.cache_gb * 2**30))
    if args.preset == "paper" and cfg.task == "2d" and "steps" not in CLASSIFY.overrides(args).get("optim", {}):
        images = sum(e.view_count() for e in train.entries)
        cfg = replace(cfg, optim=replace(cfg.optim, steps=paper_2d_steps(images, cfg.optim.batch_size)))
    out = Path(args.out)
    extra = {
        "dataset": str(Path(args.dataset).resolve()),
        "train_on": args.train_on,
        "split": args.split,
        "train_scenes": sorted({e.scene.id for e in train.entries}),
    }
    if ranks.active:
        extra["ranks"] = ranks.world
    show = not args.quiet and ranks.main
    trainer = train_run(
        out, cfg, train, args.resume, show, extra=extra, inputs=(args.dataset,), ranks=ranks, workers=args.workers
    )
    if not ranks.main:
        return 0
    copy_file(cset.splits_file, out / "splits.json", durable=True)
    print(
        f"{cfg.task} {cfg.network}: {parameter_count(trainer.model) / 1e6:.2f} M parameters, {len(train)} training "
        "scenes "
        f"of {len(cfg.class_names)} classes, {trainer.step} steps in {trainer.seconds:.0f} s"
    )
    if trainer.step < cfg.optim.steps:
        return 0
    model, cfg = load_model(out)
    # scored on val: test is scored once, when asked (eval --split test), after every choice
    metrics = _evaluate(model, cfg, cset, "val", "renders", out / "metrics.json", out / "confusion.png", args.cache_gb)
    print(
        f"val split ({metrics['count']} {'scenes' if cfg.task == '3d' else 'images'}): Acc@1 "
        f"{metrics['acc1'] * 100:.1f}%, Acc@5 {metrics['acc5'] * 100:.1f}%; wrote {out}/model.pt metrics.json "
        "confusion.png"
    )
    return 0


def _check_split_classes(cset, split: str) -> None:
    missing = sorted(set(cset.class_names) - {s.label for s in cset.scenes(split)})
    if missing:
        raise InputError(
            cset.splits_file or cset.dataset.root / "splits.json",
            f"the {split} split has no scene of class {', '.join(missing)}",
            "add scenes of that class to the train split, or delete splits.json to split again",
        )


def _evaluate(model, cfg, cset, split: str, source: str, out: Path, png: Path, cache_gb: float) -> dict:
    samples = lazy_samples(cset, split, cfg, source, int(cache_gb * 2**30))
    if not len(samples):
        raise InputError(cset.dataset.root / "splits.json", f"the {split} split is empty", "choose another --split")
    metrics = evaluate(model, cfg, samples)
    metrics.update(task=cfg.task, model=cfg.network, split=split, source=source if cfg.task == "2d" else "voxels")
    write_json_atomic(out, stamp(metrics, "classify eval"))
    confusion_png(
        png,
        metrics["confusion"],
        cfg.class_names,
        f"{cfg.task} {cfg.network}, {split}: Acc@1 {metrics['acc1'] * 100:.1f}%",
    )
    return metrics


def cmd_eval(args) -> int:
    run = Path(args.run)
    out = claim_file(args.out or run / f"metrics_{args.split}_{args.on}.json", (args.dataset,))
    claim_file(out.with_suffix(".png"), (args.dataset,))
    model, cfg = load_model(run)
    cset = open_classification(args.dataset, cfg.run.seed, cache=args.cache, user_splits=args.split_file)
    if not args.allow_training_scenes:
        scored = [s.id for s in cset.scenes(args.split)]
        refuse_training_scenes(scored, trained_scenes(run), run, args.split)
    if cset.class_names != cfg.class_names:
        raise InputError(
            Path(args.dataset),
            f"has classes {', '.join(cset.class_names)}, the model {', '.join(cfg.class_names)}",
            "evaluate on the dataset the model was trained on",
        )
    m = _evaluate(model, cfg, cset, args.split, args.on, out, out.with_suffix(".png"), args.cache_gb)
    worst = sorted((v, k) for k, v in m["per_class"].items() if v is not None)[:3]
    print(
        f"{args.split} ({args.on}): Acc@1 {m['acc1'] * 100:.1f}%, Acc@5 {m['acc5'] * 100:.1f}% over {m['count']}; "
        f"weakest: {', '.join(f'{k} {v * 100:.0f}%' for v, k in worst)}; wrote {out}"
    )
    return 0


def cmd_predict(args) -> int:
    src = Path(args.input)
    out = claim_file(args.out, (args.run, src))
    model, cfg = load_model(Path(args.run))
    results = []
    if cfg.task == "3d" or (src.is_dir() and (src / "scene.npz").is_file()) or src.suffix == ".npz":
        scene_file = src / "scene.npz" if src.is_dir() else src
        if cfg.task == "3d":
            p = sample_scores(
                model, cfg, Sample(src.name, -1, voxels=object_voxels(scene_file, cfg.stride, cfg.min_density))
            )
            results.append({"input": str(scene_file), "top5": top5(p[0], cfg.class_names)})
        else:
            views = render_views(scene_file.parent / "poses", scene_file)
            p = sample_scores(model, cfg, Sample(src.name, -1, views=views))
            results.append({"input": str(scene_file), "views": len(views), "top5": top5(p.mean(0), cfg.class_names)})
            results += [
                {"input": f"{scene_file.parent / 'poses'} view {i}", "top5": top5(q, cfg.class_names)}
                for i, q in enumerate(p)
            ]
    else:
        files = _image_files(src)
        p = sample_scores(model, cfg, Sample(src.name, -1, views=[]), images=[read_rgb(f) for f in files])
        results += [{"input": str(f), "top5": top5(q, cfg.class_names)} for f, q in zip(files, p)]
    write_json_atomic(
        out,
        stamp(
            {"model": cfg.network, "task": cfg.task, "class_names": list(cfg.class_names), "predictions": results},
            "classify predict",
        ),
    )
    best = results[0]["top5"][0]
    print(f"{len(results)} prediction(s); first: {best['class']} ({best['score']:.2f}); wrote {args.out}")
    return 0


def cmd_explain(args) -> int:
    """GradCAM++ heat maps of a 2D run over images (``learn/classification/explain.py``)."""
    src = Path(args.images)
    model, cfg = load_model(Path(args.run))
    if cfg.task != "2d":
        raise InputError(
            Path(args.run), "is a 3d run; class-activation maps are of the 2D classifiers", "pass a 2d run"
        )
    files = _image_files(src)
    out = claim(args.out, "classify explain", (args.run, src))
    summary = []
    for k in range(0, len(files), 16):
        chunk = files[k : k + 16]
        crops = [center_crop(read_rgb(f), cfg.image_size) for f in chunk]
        maps = gradcam_plus_plus(model, to_tensor(crops), default_layer(model))
        for f, crop, m in zip(chunk, crops, maps):
            write_image(out / f"{f.stem}_cam.png", overlay(crop, m.heat))
            savez_atomic(out / f"{f.stem}_cam.npz", heat=m.heat, image=crop.astype(np.float32))
            summary.append({"image": str(f), "class": cfg.class_names[m.class_index], "probability": m.probability})
    write_json_atomic(
        out / "explain.json", stamp({"layer": "layer4", "method": "GradCAM++", "maps": summary}, "explain")
    )
    print(f"{len(summary)} heat map(s) (GradCAM++ at layer4); wrote {out}/*_cam.png, *_cam.npz and explain.json")
    return 0


def cmd_prepare(args) -> int:
    """Render the random poses 2D training reads (``dataset/renders.py``)."""
    from perfception.errors import EXIT_DEFECTIVE
    from perfception.progress import Progress

    cset = open_classification(args.dataset, 0, cache=args.cache, user_splits=args.split_file)
    scenes = cset.scenes(args.split)
    if not scenes:
        raise InputError(Path(args.dataset), f"the {args.split} split has no scene", "choose another --split")
    ds = cset.dataset
    root = Path(ds.info["cache"]) if ds.info.get("source") == "release" else ds.root
    bar = Progress(len(scenes), "prepare", enabled=not args.quiet)
    bar.update(sum(map(is_prepared, scenes)))
    summary = prepare_renders(
        scenes, root, POSES.build(args, RandomPoseConfig()), ENGINE.build(args, EngineConfig()), lambda *_: bar.update()
    )
    bar.close()
    print(
        f"{len(summary.rendered)} scene(s) rendered ({summary.views} views) in {summary.seconds:.0f} s, "
        f"{len(summary.found)} rendered before, of the {len(scenes)} of the {args.split} split; logs in {root}/logs"
    )
    for sid, reason in summary.refused.items():
        print(f"  {sid}: {reason}")
    return EXIT_DEFECTIVE if summary.refused else 0


def _image_files(src: Path) -> list[Path]:
    """An image, or a folder's images (not a render's extra layers)."""
    files = (
        sorted(f for f in src.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and not _is_layer(f))
        if src.is_dir()
        else [src]
    )
    if not files or not src.exists():
        raise InputError(src, "holds no image (png/jpg)", "pass an image or a folder of images")
    return files


def _is_layer(f: Path) -> bool:
    """A render's extra layer (``_fg``, ``_bg``, ``_mask``, ``_depth``), not an image to classify."""
    return f.stem.rsplit("_", 1)[-1] in ("fg", "bg", "mask", "depth")


def _arguments(name: str, p: argparse.ArgumentParser) -> None:
    if name in ("train", "eval"):
        add_split_arguments(p, name)
        add_loading_arguments(p, name)
    if name == "prepare":
        p.add_argument("dataset")
        p.add_argument("--split", choices=(*SPLITS, ALL), default=ALL, help="the scenes to render (default: all)")
        p.add_argument("--split-file", default=None, help="a split file of scene names (as train's)")
        p.add_argument("--cache", default=None, metavar="DIR", help="where a released dataset's scenes are converted")
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        POSES.add_to(p, RandomPoseConfig())
        ENGINE.add_to(p, EngineConfig())
    if name == "train":
        add_preset_argument(p)
        p.add_argument(
            "--train-on", choices=("renders", "photos"), default="renders", help="2d: train images (default renders)"
        )
    elif name == "explain":
        p.add_argument("run")
        p.add_argument("images", help="an image or a folder of images")
        p.add_argument("--out", required=True, help="folder of heat maps (NAME_cam.png, NAME_cam.npz, explain.json)")
    elif name == "eval":
        p.add_argument(
            "--on", choices=("renders", "photos"), default="renders", help="2d: test images (default renders)"
        )
        p.add_argument(
            "--out", default=None, help="metrics file (default RUN/metrics_SPLIT_ON.json, and a .png beside it)"
        )


def main(argv=None) -> int:
    commands = {
        "train": ("train a 3D or 2D classifier on a dataset folder", cmd_train),
        "eval": ("Acc@1/5, per-class accuracy and the confusion matrix on a split", cmd_eval),
        "predict": (
            "top-5 classes of scenes or images (INPUT: a scene file or folder, an image or a folder of them)",
            cmd_predict,
        ),
        "explain": ("GradCAM++ heat maps of a 2D run over images (IMAGES: an image or a folder)", cmd_explain),
        "prepare": ("render each scene's random poses for 2D training (a release ships scenes only)", cmd_prepare),
    }
    return train_eval_predict(
        __doc__.splitlines()[0], commands, argv, options=CLASSIFY, base=ClassifyConfig(), extra=_arguments
    )


if __name__ == "__main__":
    run_app(main)
