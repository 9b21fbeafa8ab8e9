"""3D semantic segmentation on Plenoxel voxels (or labelled point clouds).

    python apps/segment.py label SCENE_FILE LABELLED_PLY [--out LABELS.npz] [--max-distance 0.05]
    python apps/segment.py train DATASET --out RUN [--model Res16UNet14A|18A|34C] [--features none|D|SH|SH+D|RGB]
                                 [--steps N] [--batch-size B] [--no-augment] [--resume] [--split train]
                                 [--preset paper]
    python apps/segment.py eval RUN DATASET [--split val] [--out metrics.json]
    python apps/segment.py predict RUN SCENE_FILE_OR_PLY --out DIR

Labels are the ScanNet 20 benchmark classes (from NYU40 ids); unlabelled voxels
carry the ignore label 255. A DATASET is a folder of fitted scenes (each a
folder with scene.npz and labels.npz) or of labelled clouds (*.labels.ply).
train takes the train split, eval the val split (--split; where the splits
come from: perfception/dataset/splits.py), and eval refuses scenes the
model was trained on unless --allow-training-scenes.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from perfception.cli import ConfigOptions, add_loading_arguments, run_app, scale_type, train_eval_predict
from perfception.dataset.labels import label_scene_file
from perfception.dataset.splits import add_split_arguments, refuse_training_scenes, scene_key
from perfception.errors import InputError
from perfception.geometry.classes import palette_colors
from perfception.geometry.ply import write_ply
from perfception.io import savez_atomic, write_json_atomic
from perfception.learn.config import SHORT_FLAGS
from perfception.learn.distributed import from_env, rank_device
from perfception.learn.models import parameter_count
from perfception.learn.presets import PAPER, add_preset_argument
from perfception.learn.segmentation.data import (
    SplitSelection,
    lazy_entries,
    scene_from_cloud,
    scene_from_fit,
    select_split,
)
from perfception.learn.segmentation.train import SegmentConfig, evaluate, load_model, predict, train_run
from perfception.learn.training import trained_scenes
from perfception.run.folder import claim, claim_file, stamp

TRAIN = ConfigOptions(
    SegmentConfig,
    exclude=("class_names", "augment.elastic"),
    flags={"augment.enabled": "--augment"},
    title="training options",
    short=SHORT_FLAGS,
)


def cmd_label(args) -> int:
    res = label_scene_file(args.scene_file, args.labelled_ply, args.max_distance, args.out)
    top = ", ".join(f"{k} {v}" for k, v in sorted(res.counts.items(), key=lambda kv: -kv[1])[:6])
    print(
        f"{res.voxels} voxels, {res.labels.share_labelled * 100:.1f}% labelled within {args.max_distance * 100:.0f} "
        f"cm ({top}); wrote {res.path}"
    )
    return 0


def _split_scenes(args, cfg: SegmentConfig, trained: list | None = None) -> tuple[list, SplitSelection]:
    """The labelled scenes of ``--split`` as ``cfg`` voxelises them (a
    release through --scannet / --cache); with ``trained``, the scenes a
    model was trained on are refused before any is read."""
    sel = select_split(Path(args.dataset), args.split, args.split_file, args.scannet, args.cache, cfg.run.seed)
    if trained is not None and not args.allow_training_scenes:
        refuse_training_scenes([e.name for e in sel.entries], trained, Path(args.run), sel.split)
    budget = int(args.cache_gb * 2**30)
    scenes = lazy_entries(sel.entries, budget, cfg.voxel_size, cfg.class_names, cfg.min_density)
    return scenes, sel


def cmd_train(args) -> int:
    base = SegmentConfig()
    if args.preset == "paper":  # the paper's schedule; options given still override it
        base = replace(base, optim=PAPER["segment"])
    cfg = TRAIN.build(args, base)
    ranks = from_env(cfg.run.device)  # several under torchrun (perfception/learn/distributed.py)
    cfg = replace(cfg, run=replace(cfg.run, device=rank_device(cfg.run.device, ranks)))
    scenes, sel = _split_scenes(args, cfg)
    names = [scene_key(e.name) for e in scenes.entries]
    record = {"split": sel.split, "splits": sel.splits.to_json(), "train_scenes": names}
    if ranks.active:
        record["ranks"] = ranks.world
    show = not args.quiet and ranks.main
    trainer = train_run(Path(args.out), cfg, scenes, args.resume, show, extra=record, ranks=ranks, workers=args.workers)
    if not ranks.main:
        return 0
    print(
        f"{cfg.model}: {parameter_count(trainer.model) / 1e6:.2f} M parameters, {len(scenes)} scenes of the "
        f"{sel.split} split ({sel.splits.source}), {trainer.step} steps in {trainer.seconds:.0f} s; "
        f"wrote {args.out}/model.pt"
    )
    return 0


def cmd_eval(args) -> int:
    out = claim_file(args.out or Path(args.run) / "metrics.json", (args.dataset,))
    model, cfg = load_model(Path(args.run))
    scenes, sel = _split_scenes(args, cfg, trained_scenes(Path(args.run)))
    metrics = evaluate(model, cfg, scenes)
    metrics.update(split=sel.split, splits_source=sel.splits.source)
    write_json_atomic(out, stamp(metrics, "segment eval"))
    present = ", ".join(f"{n} {metrics['per_class'][n]['iou'] * 100:.0f}" for n in metrics["classes_present"])
    print(
        f"{sel.split} split, {len(scenes)} scenes: mIoU {metrics['miou'] * 100:.2f}%  "
        f"mAcc {metrics['macc'] * 100:.2f}% over {len(metrics['classes_present'])} classes present ({present}); "
        f"wrote {out}"
    )
    return 0


def cmd_predict(args) -> int:
    src = Path(args.input)
    out = claim(args.out, "segment predict", (args.run, src))
    model, cfg = load_model(Path(args.run))
    if src.is_dir() or (src.suffix == ".npz" and "label" not in src.name):
        scene = scene_from_fit(src, min_density=cfg.min_density, load_labels=False)
    elif "label" in src.name:
        scene = scene_from_cloud(src, cfg.voxel_size, cfg.class_names)
    else:
        scene = _plain_cloud(src, cfg)
    if len(scene) == 0:
        raise InputError(src, "the scene has no voxels", "refit it or pass a non-empty cloud")
    pred, prob = predict(model, cfg, scene)
    conf = prob.max(1).astype(np.float32)
    write_ply(
        out / "prediction.ply",
        scene.centers,
        palette_colors(pred),
        {"label": pred.astype(np.uint16), "confidence": conf},
    )
    savez_atomic(
        out / "prediction.npz",
        centers=scene.centers,
        labels=pred.astype(np.uint8),
        confidence=conf,
        class_names=np.array(list(cfg.class_names)),
        voxel_size=np.array(scene.voxel_size),
    )
    counts = np.bincount(pred, minlength=len(cfg.class_names))
    top = ", ".join(f"{cfg.class_names[i]} {counts[i]}" for i in np.argsort(-counts)[:5] if counts[i])
    print(f"{len(pred)} voxels classified ({top}); wrote {out}/prediction.ply and prediction.npz")
    return 0


def _plain_cloud(path: Path, cfg):
    """An unlabelled cloud (PLY with colours) for prediction."""
    import open3d as o3d

    from perfception.learn.segmentation.data import voxelize_cloud

    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points)
    if len(pts) == 0:
        raise InputError(path, "the cloud has no points", "pass a non-empty PLY")
    cols = (np.asarray(pc.colors) * 255).astype(np.uint8) if pc.has_colors() else None
    return voxelize_cloud(path.stem, pts, None, cols, cfg.voxel_size, path)


def _arguments(name: str, p: argparse.ArgumentParser) -> None:
    if name in ("train", "eval"):
        add_split_arguments(p, name)
        add_loading_arguments(p, name)
    if name == "train":
        add_preset_argument(p)
    if name == "label":
        p.add_argument("scene_file")
        p.add_argument("labelled_ply")
        p.add_argument("--out", default=None, help="labels file (default: labels.npz beside the scene file)")
        p.add_argument(
            "--max-distance",
            type=scale_type("--max-distance", 0.0, 100.0),
            default=0.05,
            help="metres to the nearest labelled point",
        )
    elif name == "eval":
        p.add_argument("--out", default=None, help="metrics file (default RUN/metrics.json)")


def main(argv=None) -> int:
    commands = {
        "label": ("voxel labels for one fitted scene from a labelled cloud", cmd_label),
        "train": ("train a Res16UNet on a dataset folder", cmd_train),
        "eval": ("mIoU / mAcc of a trained run on a dataset", cmd_eval),
        "predict": ("per-voxel classes of a fitted scene or a point cloud (INPUT)", cmd_predict),
    }
    return train_eval_predict(
        __doc__.splitlines()[0], commands, argv, options=TRAIN, base=SegmentConfig(), extra=_arguments
    )


if __name__ == "__main__":
    run_app(main)
