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
from ..augment import NO_AUGMENT, SEGMENTATION_AUGMENT, AugmentConfig, augment_points, per_sample
from ..config import SgdConfig, TrainerConfig, TrainRunConfig
from ..distributed import Ranks
from ..loading import SceneCache, draw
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


@dataclass
class VoxelBatch:
    """A batch as CPU arrays, before its sparse tensor is built (what a
    DataLoader worker hands over): ``coords`` (N, 4) int64 (batch, x, y, z),
    ``feats`` (N, C), ``labels`` (N,), and per scene its ``inverse`` rows and size."""

    coords: torch.Tensor
    feats: torch.Tensor
    labels: torch.Tensor
    inverse: list
    sizes: list

    def to_batch(self, device="cpu", dtype: torch.dtype = torch.float32) -> Batch:
        x = SparseTensor.from_coords(self.coords.to(device), self.feats.to(device, dtype))
        return Batch(x, self.labels.to(device), self.inverse, self.sizes)


def quantize(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates of points; exactly one per voxel for the
    centres of a regular grid of that size."""
    return np.floor((points - points.min(0)) / voxel_size + 0.5).astype(np.int64)


def make_batch(
    scenes: Sequence[VoxelScene],
    features: str,
    augment: AugmentConfig,
    rng,
    device="cpu",
    dtype: torch.dtype = torch.float32,
) -> Batch:
    """The scenes augmented and voxelised as one sparse tensor (batch index =
    position); ``rng`` a generator, or one per scene (:func:`..augment.per_sample`)."""
    return voxel_batch(scenes, features, augment, rng).to_batch(device, dtype)


def voxel_batch(scenes: Sequence[VoxelScene], features: str, augment: AugmentConfig, rng) -> VoxelBatch:
    """:func:`make_batch`'s arrays, on the CPU."""
    coords, feats, labels, inverse, sizes = [], [], [], [], []
    offset = 0
    for b, (s, g) in enumerate(zip(scenes, per_sample(rng, len(scenes)), strict=True)):
        f = s.features(features)
        lab = s.labels if s.labels is not None else np.full(len(s), IGNORE_LABEL, np.int64)
        p, f, lab = augment_points(s.centers, f, lab, augment, g)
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
    return VoxelBatch(torch.cat(coords), torch.cat(feats), torch.cat(labels), inverse, sizes)


def build_model(cfg: SegmentConfig) -> torch.nn.Module:
    if cfg.features not in FEATURE_MODES:
        raise InputError(None, f"unknown feature mode {cfg.features!r}", f"choose one of {', '.join(FEATURE_MODES)}")
    torch.manual_seed(cfg.run.seed)
    net = res16unet(cfg.model, FEATURE_MODES[cfg.features], len(cfg.class_names), bn_momentum=cfg.bn_momentum)
    return net.to(cfg.run.device, cfg.run.torch_dtype)


CHECKPOINT_FORMAT = "perfception-segmentation-checkpoint"
MODEL_FORMAT = "perfception-segmentation-model"


class SegmentTrainer(SgdTrainer):
    """One segmentation training run on ``scenes`` (see :mod:`..training`)."""

    program = "segment train"
    checkpoint_format = CHECKPOINT_FORMAT
    model_format = MODEL_FORMAT

    def __init__(self, cfg: SegmentConfig, scenes: Sequence[VoxelScene], ranks: Ranks = Ranks(), workers: int = 0):
        """``scenes``: a list, or a :class:`..loading.SceneCache` (read as
        batches need them); ``workers``: DataLoader processes making the
        batches ahead (0: this process)."""
        if not len(scenes):
            raise InputError(None, "no training scene", "pass a dataset folder with labelled scenes")
        self.scenes = self.hold(scenes, workers)
        if not isinstance(scenes, SceneCache):
            for s in self.scenes:
                s.features(cfg.features)  # fail early on a feature mode the data cannot give
        super().__init__(cfg, build_model(cfg), ranks)
        self.running = np.zeros((len(cfg.class_names),) * 2, np.int64)

    def postfix(self, entry: dict) -> str:
        return f"loss {entry['loss']:.3f} mIoU {entry['running_miou'] * 100:.1f}%"

    def batch_arrays(self, step: int) -> VoxelBatch:
        """This rank's share of step ``step``'s global batch, from the step alone (:mod:`..loading`)."""
        c = self.cfg
        mine = self.share(draw(c.run.seed, step, len(self.scenes), c.optim.batch_size), step)
        return voxel_batch([self.scenes[i] for _, i in mine], c.features, c.augment, [g for g, _ in mine])

    def train_step(self) -> dict:
        c = self.cfg
        batch = self.next_batch().to_batch(c.run.device, c.run.torch_dtype)
        logits = self.model(batch.x).feats
        # the mean over the global batch's labelled voxels, whichever rank holds them
        local = F.cross_entropy(logits, batch.labels, ignore_index=IGNORE_LABEL, reduction="sum")
        loss, logged = self.ranks.global_mean(local, int((batch.labels != IGNORE_LABEL).sum()))
        self.optimise(loss)
        cm = confusion(logits.argmax(1).cpu().numpy(), batch.labels.cpu().numpy(), len(c.class_names))
        cm = self.ranks.all_sum(torch.from_numpy(cm)).numpy()
        self.running = (self.running * 0.9).astype(np.int64) + cm
        return {"loss": logged, "running_miou": scores(self.running, c.class_names)["miou"] or 0.0}


def train_run(
    run_dir: Path,
    cfg: SegmentConfig,
    scenes: Sequence[VoxelScene],
    resume=False,
    show_progress=True,
    extra: dict | None = None,
    ranks: Ranks = Ranks(),
    workers: int = 0,
):
    """Train into ``run_dir`` (see :func:`..training.train_in_folder`); the
    :class:`SegmentTrainer`, trained (this rank's, of ``ranks``).
    ``config.json`` records the scenes (and ``extra``: the split, for one)."""
    if isinstance(scenes, SceneCache):  # where the scenes are, none of them read
        sources = [e.where() for e in scenes.entries]
        names = [str(p) for p in sources]
    else:
        sources = [s.source for s in scenes]
        names = [str(s.source or s.name) for s in scenes]
    extra = {"scenes": names, **(extra or {})}
    trainer = SegmentTrainer(cfg, scenes, ranks, workers)
    return train_in_folder(run_dir, trainer, resume, show_progress, extra=extra, inputs=sources)


def load_model(run_or_file: Path):
    """(model, config) from a run folder (``model.pt``) or a model file."""
    return load_trained(run_or_file, MODEL_FORMAT, SegmentConfig, build_model, "apps/segment.py")


def predict(model, cfg: SegmentConfig, scene: VoxelScene) -> tuple[np.ndarray, np.ndarray]:
    """Per-voxel classes (N,) and class probabilities (N, C) of one scene (no augmentation)."""
    dtype = next(model.parameters()).dtype
    batch = make_batch([scene], cfg.features, NO_AUGMENT, np.random.default_rng(0), model_device(model), dtype)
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
