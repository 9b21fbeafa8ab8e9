"""Training, evaluating and applying Res16UNet segmentation networks.

Training follows the paper: SGD with momentum 0.9, learning rate 0.1 with
cosine annealing to 0, weight decay 1e-4, cross-entropy ignoring
:data:`IGNORE_LABEL`. Each iteration draws ``batch_size`` scenes (seeded),
augments them (:mod:`.augment`), quantises them at their voxel size and
runs one step. A run folder holds ``config.json``, ``checkpoint.pt`` (every
``checkpoint_every`` iterations; ``resume`` continues it), ``train_log.jsonl``
and, at the end, ``model.pt``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from ...errors import InputError
from ...geometry.classes import IGNORE_LABEL, SCANNET20_NAMES
from ...io import atomic_path, write_json_atomic
from ...options import ConfigError, check_fields
from ...progress import Progress
from ..models import res16unet
from ..models.res16unet import CONFIGS as UNET_CONFIGS
from ..runlog import keep_log_until
from ..sparse import SparseTensor, voxelize
from .augment import NO_AUGMENT, AugmentConfig, augment_points
from .data import FEATURE_MODES, VoxelScene
from .metrics import confusion, scores


@dataclass(frozen=True)
class TrainConfig:
    """Every option of a training run (paper defaults where it gives them).

    Attributes:
        model: the network (Res16UNet14A, Res16UNet18A or Res16UNet34C).
        features: per-voxel input: none (ones), D (density), SH, SH+D, or RGB (point clouds).
        iterations: optimisation steps.
        batch_size: scenes per step.
        lr: initial learning rate (paper: 0.1 at batch 8; scale it linearly for smaller batches).
        momentum: SGD momentum.
        weight_decay: SGD weight decay.
        voxel_size: voxel edge for point-cloud datasets (m).
        min_density: fitted scenes: drop voxels below this density.
        seed: seeds the scene draws, augmentation and initialisation.
        checkpoint_every: iterations between checkpoints (resume points).
        augment: the training augmentations.
        class_names: the label set (ScanNet-20).
        bn_momentum: batch-norm running-statistics momentum.
        device: cpu or cuda.
    """

    model: str = "Res16UNet14A"
    features: Literal["none", "D", "SH", "SH+D", "RGB"] = "SH+D"
    iterations: int = 1000
    batch_size: int = 2
    lr: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    voxel_size: float = 0.05
    min_density: float = 0.0
    seed: int = 0
    checkpoint_every: int = 100
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    class_names: tuple = SCANNET20_NAMES
    bn_momentum: float = 0.02
    device: str = "cpu"

    def __post_init__(self):
        check_fields(
            self, positive=("iterations", "batch_size", "lr", "voxel_size", "checkpoint_every"),
            nonnegative=("momentum", "weight_decay", "min_density", "seed"), fraction=("bn_momentum",),
        )  # fmt: skip
        if self.model not in UNET_CONFIGS:
            raise ConfigError("model", self.model, "is not a known network", f"use one of {', '.join(UNET_CONFIGS)}")

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(d: dict) -> TrainConfig:
        d = dict(d)
        if isinstance(d.get("augment"), dict):
            a = dict(d["augment"])
            a["scale"] = tuple(a["scale"]) if a.get("scale") is not None else None
            a["elastic"] = tuple(tuple(x) for x in a.get("elastic", ()))
            d["augment"] = AugmentConfig(**a)
        if isinstance(d.get("class_names"), list):
            d["class_names"] = tuple(d["class_names"])
        known = {f.name for f in fields(TrainConfig)}
        return TrainConfig(**{k: v for k, v in d.items() if k in known})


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


def build_model(cfg: TrainConfig) -> torch.nn.Module:
    if cfg.features not in FEATURE_MODES:
        raise InputError(None, f"unknown feature mode {cfg.features!r}", f"choose one of {', '.join(FEATURE_MODES)}")
    torch.manual_seed(cfg.seed)
    return res16unet(cfg.model, FEATURE_MODES[cfg.features], len(cfg.class_names), bn_momentum=cfg.bn_momentum).to(
        cfg.device
    )


class Trainer:
    def __init__(self, cfg: TrainConfig, scenes: Sequence[VoxelScene]):
        if not scenes:
            raise InputError(None, "no training scene", "pass a dataset folder with labelled scenes")
        self.cfg = cfg
        self.scenes = list(scenes)
        for s in self.scenes:
            s.features(cfg.features)  # fail early on a feature mode the data cannot give
        self.model = build_model(cfg)
        self.opt = torch.optim.SGD(
            self.model.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay
        )
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, T_max=max(1, cfg.iterations))
        self.rng = np.random.default_rng(cfg.seed)
        self.iteration = 0
        self.seconds = 0.0

    def step(self) -> tuple[float, np.ndarray]:
        self.model.train()
        t = time.perf_counter()
        pick = self.rng.integers(0, len(self.scenes), self.cfg.batch_size)
        batch = make_batch(
            [self.scenes[i] for i in pick], self.cfg.features, self.cfg.augment, self.rng, self.cfg.device
        )
        logits = self.model(batch.x).feats
        loss = F.cross_entropy(logits, batch.labels, ignore_index=IGNORE_LABEL)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.iteration += 1
        self.seconds += time.perf_counter() - t
        cm = confusion(logits.argmax(1).cpu().numpy(), batch.labels.cpu().numpy(), len(self.cfg.class_names))
        return float(loss.detach()), cm

    def run(self, run_dir: Path | None = None, show_progress: bool = True, until: int | None = None) -> list:
        c = self.cfg
        until = c.iterations if until is None else min(until, c.iterations)
        bar = Progress(c.iterations, "train", enabled=show_progress, initial=self.iteration, log_every=5.0)
        history = []
        running = np.zeros((len(c.class_names),) * 2, np.int64)
        while self.iteration < until:
            loss, cm = self.step()
            running = (running * 0.9).astype(np.int64) + cm
            miou = scores(running, c.class_names)["miou"] or 0.0
            history.append(
                {"iteration": self.iteration, "loss": loss, "running_miou": miou, "lr": self.sched.get_last_lr()[0]}
            )
            bar.update(postfix=f"loss {loss:.3f} mIoU {miou * 100:.1f}%")
            if run_dir is not None:
                with open(Path(run_dir) / "train_log.jsonl", "a") as f:
                    f.write(json.dumps(history[-1]) + "\n")
                if self.iteration % c.checkpoint_every == 0 or self.iteration == until:
                    self.save_checkpoint(Path(run_dir) / "checkpoint.pt")
        bar.close()
        return history

    def save_checkpoint(self, path: Path) -> None:
        state = {
            "format": "perfception-segmentation-checkpoint",
            "config": self.cfg.to_json(),
            "iteration": self.iteration,
            "seconds": self.seconds,
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng": self.rng.bit_generator.state,
        }
        with atomic_path(path) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self, path: Path) -> None:
        try:
            state = torch.load(path, map_location=self.cfg.device, weights_only=False)
        except Exception as e:
            raise InputError(
                path, f"the checkpoint cannot be read ({type(e).__name__})", "delete it to start over"
            ) from None
        if state.get("format") != "perfception-segmentation-checkpoint":
            raise InputError(path, "is not a segmentation checkpoint", "delete it to start over")
        if TrainConfig.from_json(state["config"]).to_json() != self.cfg.to_json():
            raise InputError(
                path,
                "was written with other training options",
                "resume with the same options, or delete the checkpoint",
            )
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.rng.bit_generator.state = state["rng"]
        self.iteration = int(state["iteration"])
        self.seconds = float(state["seconds"])

    def save_model(self, path: Path) -> None:
        state = {
            "format": "perfception-segmentation-model",
            "config": self.cfg.to_json(),
            "model": self.model.state_dict(),
            "iterations": self.iteration,
            "seconds": self.seconds,
        }
        with atomic_path(path) as tmp:
            torch.save(state, tmp)


def train_run(
    run_dir: Path,
    cfg: TrainConfig,
    scenes: Sequence[VoxelScene],
    resume: bool = False,
    show_progress: bool = True,
    stop_after: int | None = None,
) -> Trainer:
    """Train into ``run_dir`` (see the module docstring)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists() and not resume:
        raise InputError(
            ckpt,
            "a previous training run's checkpoint is in the run folder",
            "pass --resume to continue it, or choose another --out",
        )
    trainer = Trainer(cfg, scenes)
    if resume and ckpt.exists():
        trainer.load_checkpoint(ckpt)
        keep_log_until(run_dir / "train_log.jsonl", trainer.iteration)
    write_json_atomic(run_dir / "config.json", {**cfg.to_json(), "scenes": [str(s.source or s.name) for s in scenes]})
    until = None if stop_after is None else trainer.iteration + stop_after
    trainer.run(run_dir, show_progress, until)
    if trainer.iteration >= cfg.iterations:
        trainer.save_model(run_dir / "model.pt")
    return trainer


def load_model(run_or_file: Path):
    """(model, config) from a run folder (``model.pt``) or a model file."""
    p = Path(run_or_file)
    if p.is_dir():
        p = p / "model.pt"
    if not p.is_file():
        raise InputError(p, "no trained model here", "train first (apps/segment.py train), and point at its run folder")
    try:
        state = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:
        raise InputError(p, f"cannot be read ({type(e).__name__})", "train again") from None
    if state.get("format") != "perfception-segmentation-model":
        raise InputError(
            p, "is not a perfception segmentation model", "point at a run folder from apps/segment.py train"
        )
    cfg = TrainConfig.from_json(state["config"])
    model = build_model(replace(cfg, device="cpu"))
    model.load_state_dict(state["model"])
    model.eval()
    return model, cfg


def predict(model, cfg: TrainConfig, scene: VoxelScene) -> tuple[np.ndarray, np.ndarray]:
    """Per-voxel classes (N,) and class probabilities (N, C) of one scene (no augmentation)."""
    batch = make_batch([scene], cfg.features, NO_AUGMENT, np.random.default_rng(0))
    with torch.no_grad():
        logits = model(batch.x).feats
    prob = torch.softmax(logits, 1)[batch.inverse[0]]
    return prob.argmax(1).numpy(), prob.numpy()


def evaluate(model, cfg: TrainConfig, scenes: Sequence[VoxelScene]) -> dict:
    """mIoU, mAcc, per-class IoU and accuracy and the confusion matrix over scenes."""
    cm = np.zeros((len(cfg.class_names),) * 2, np.int64)
    per_scene = []
    for s in scenes:
        pred, _ = predict(model, cfg, s)
        c = confusion(pred, s.labels, len(cfg.class_names))
        cm += c
        sc = scores(c, cfg.class_names)
        per_scene.append({"scene": s.name, "miou": sc["miou"], "macc": sc["macc"], "voxels": len(s)})
    out = scores(cm, cfg.class_names)
    out["confusion"] = cm.tolist()
    out["class_names"] = list(cfg.class_names)
    out["per_scene"] = per_scene
    return out
