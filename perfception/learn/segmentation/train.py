"""Training, evaluating and applying Res16UNet segmentation networks.

Training follows the paper: SGD with momentum 0.9, learning rate 0.1 with
cosine annealing to 0, weight decay 1e-4, cross-entropy ignoring
:data:`IGNORE_LABEL`. Each step draws ``batch_size`` scenes (seeded),
augments them (:mod:`.augment`), quantises them at their voxel size and
runs one step. A run folder holds ``config.json``, ``checkpoint.pt`` (every
``run.checkpoint_every`` steps; ``resume`` continues it), ``train_log.jsonl``
and, at the end, ``model.pt``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from ...errors import InputError
from ...geometry.classes import IGNORE_LABEL, SCANNET20_NAMES
from ...options import ConfigError, fraction, nonnegative, positive
from ..augment import NO_AUGMENT, SEGMENTATION_AUGMENT, AugmentConfig, augment_points
from ..config import SgdConfig, TrainerConfig, TrainRunConfig
from ..models import res16unet
from ..models.res16unet import CONFIGS as UNET_CONFIGS
from ..sparse import SparseTensor, voxelize
from ..training import SgdTrainer, load_trained, model_device, train_in_folder
from .data import FEATURE_MODES, VoxelScene
from .metrics import confusion, scores


@dataclass(frozen=True)
class SegmentConfig(TrainerConfig):
    """Every option of a training run (paper defaults where it gives them).

    Attributes:
        model: the network (Res16UNet14A, Res16UNet18A or Res16UNet34C).
        features: per-voxel input: none (ones), D (density), SH, SH+D, or RGB (point clouds).
        voxel_size: voxel edge for point-cloud datasets (m).
        min_density: fitted scenes: drop voxels below this density.
        augment: the training augmentations.
        class_names: the label set (ScanNet-20).
        bn_momentum: batch-norm running-statistics momentum.
        optim: SGD and its schedule (paper: lr 0.1 at batch 8; scale it
            linearly for smaller batches).
        run: checkpoints, seed and device.
    """

    model: str = "Res16UNet14A"
    features: Literal["none", "D", "SH", "SH+D", "RGB"] = "SH+D"
    voxel_size: float = positive(0.05)
    min_density: float = nonnegative(0.0)
    augment: AugmentConfig = SEGMENTATION_AUGMENT
    class_names: tuple = SCANNET20_NAMES
    bn_momentum: float = fraction(0.02)
    optim: SgdConfig = SgdConfig()
    run: TrainRunConfig = TrainRunConfig()

    def __post_init__(self):
        super().__post_init__()
        if self.model not in UNET_CONFIGS:
            raise ConfigError("model", self.model, "is not a known network", f"use one of {', '.join(UNET_CONFIGS)}")


@dataclass
class Batch:
    x: SparseTensor
    labels: torch.Tensor
    inverse: list  # per scene: (N_scene,) row in the batch of each original voxel
    sizes: list


def quantize(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates of points; exactly one per voxel for the
    centres of a regular grid of that size."""
    return np.floor((points - points.min(0)) / voxel_size + 0.5).astype(np.int64)


def make_batch(
    scenes: Sequence[VoxelScene], features: str, augment: AugmentConfig, rng: np.random.Generator, device="cpu"
) -> Batch:
    coords, feats, labels, inverse, sizes = [], [], [], [], []
    offset = 0
    for b, s in enumerate(scenes):
        f = s.features(features)
        lab = s.labels if s.labels is not None else np.full(len(s), IGNORE_LABEL, np.int64)
        p, f, lab = augment_points(s.centers, f, lab, augment, rng)
        q = quantize(p, s.voxel_size)
        v = voxelize(
            torch.from_numpy(q.astype(np.float64) + 0.5),
            1.0,
            torch.from_numpy(f.astype(np.float32)),
            torch.from_numpy(lab),
            torch.full((len(q),), b, dtype=torch.int64),
        )
        coords.append(v.coords)
        feats.append(v.feats)
        labels.append(v.labels)
        inverse.append(v.inverse + offset)
        sizes.append(len(v.coords))
        offset += len(v.coords)
    x = SparseTensor.from_coords(torch.cat(coords).to(device), torch.cat(feats).to(device))
    return Batch(x, torch.cat(labels).to(device), inverse, sizes)


def build_model(cfg: SegmentConfig) -> torch.nn.Module:
    if cfg.features not in FEATURE_MODES:
        raise InputError(None, f"unknown feature mode {cfg.features!r}", f"choose one of {', '.join(FEATURE_MODES)}")
    torch.manual_seed(cfg.run.seed)
    return res16unet(cfg.model, FEATURE_MODES[cfg.features], len(cfg.class_names), bn_momentum=cfg.bn_momentum).to(
        cfg.run.device
    )


CHECKPOINT_FORMAT = "perfception-segmentation-checkpoint"
MODEL_FORMAT = "perfception-segmentation-model"


class SegmentTrainer(SgdTrainer):
    """One segmentation training run on ``scenes`` (see :mod:`..training`)."""

    program = "segment train"
    checkpoint_format = CHECKPOINT_FORMAT
    model_format = MODEL_FORMAT

    def __init__(self, cfg: SegmentConfig, scenes: Sequence[VoxelScene]):
        if not scenes:
            raise InputError(None, "no training scene", "pass a dataset folder with labelled scenes")
        self.scenes = list(scenes)
        for s in self.scenes:
            s.features(cfg.features)  # fail early on a feature mode the data cannot give
        super().__init__(cfg, build_model(cfg))
        self.running = np.zeros((len(cfg.class_names),) * 2, np.int64)

    def postfix(self, entry: dict) -> str:
        return f"loss {entry['loss']:.3f} mIoU {entry['running_miou'] * 100:.1f}%"

    def train_step(self) -> dict:
        c = self.cfg
        pick = self.rng.integers(0, len(self.scenes), c.optim.batch_size)
        batch = make_batch([self.scenes[i] for i in pick], c.features, c.augment, self.rng, c.run.device)
        logits = self.model(batch.x).feats
        loss = F.cross_entropy(logits, batch.labels, ignore_index=IGNORE_LABEL)
        self.optimise(loss)
        cm = confusion(logits.argmax(1).cpu().numpy(), batch.labels.cpu().numpy(), len(c.class_names))
        self.running = (self.running * 0.9).astype(np.int64) + cm
        return {"loss": float(loss.detach()), "running_miou": scores(self.running, c.class_names)["miou"] or 0.0}


def train_run(run_dir: Path, cfg: SegmentConfig, scenes: Sequence[VoxelScene], resume=False, show_progress=True):
    """Train into ``run_dir`` (see :func:`..training.train_in_folder`); the
    :class:`SegmentTrainer`, trained. ``config.json`` records the scenes."""
    extra = {"scenes": [str(s.source or s.name) for s in scenes]}
    trainer = SegmentTrainer(cfg, scenes)
    return train_in_folder(run_dir, trainer, resume, show_progress, extra=extra, inputs=[s.source for s in scenes])


def load_model(run_or_file: Path):
    """(model, config) from a run folder (``model.pt``) or a model file."""
    return load_trained(run_or_file, MODEL_FORMAT, SegmentConfig, build_model, "apps/segment.py")


def predict(model, cfg: SegmentConfig, scene: VoxelScene) -> tuple[np.ndarray, np.ndarray]:
    """Per-voxel classes (N,) and class probabilities (N, C) of one scene (no augmentation)."""
    batch = make_batch([scene], cfg.features, NO_AUGMENT, np.random.default_rng(0), model_device(model))
    with torch.no_grad():
        logits = model(batch.x).feats
    prob = torch.softmax(logits, 1)[batch.inverse[0].to(logits.device)].cpu()
    return prob.argmax(1).numpy(), prob.numpy()


def evaluate(model, cfg: SegmentConfig, scenes: Sequence[VoxelScene]) -> dict:
    """mIoU, mAcc, per-class IoU and accuracy and the confusion matrix over
    scenes, and each scene's scores and confusion matrix (``per_scene``)."""
    cm = np.zeros((len(cfg.class_names),) * 2, np.int64)
    per_scene = []
    for s in scenes:
        pred, _ = predict(model, cfg, s)
        c = confusion(pred, s.labels, len(cfg.class_names))
        cm += c
        sc = scores(c, cfg.class_names)
        per_scene.append(
            {"scene": s.name, "miou": sc["miou"], "macc": sc["macc"], "voxels": len(s), "confusion": c.tolist()}
        )
    out = scores(cm, cfg.class_names)
    out["confusion"] = cm.tolist()
    out["class_names"] = list(cfg.class_names)
    out["per_scene"] = per_scene
    return out
