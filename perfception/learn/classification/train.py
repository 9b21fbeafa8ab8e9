"""Training, evaluating and applying scene classifiers (PeRFception-CO3D's
tasks): 3D on a scene's voxels, 2D on its renders.

3D: a sparse ResNet (14/18/34/50/101) with global pooling; SGD, learning
rate 0.1, momentum 0.9, weight decay 1e-4, a short linear warm-up, then a cosine schedule; a batch is
``batch_size`` training scenes, augmented (:mod:`.samples`).

2D: a torchvision-layout ResNet / ResNeXt / WideResNet; the paper's recipe:
cross-entropy with label smoothing 0.005, no weight decay on biases and
batch norms, each residual block's last batch norm initialised to zero,
SGD momentum 0.9, linear warm-up then cosine, weight decay 1e-4; random
resized crop, flip, colour jitter, and background augmentation with
probability ``bg_aug``.

A run folder holds ``config.json``, ``checkpoint.pt`` (every
``checkpoint_every`` iterations; resume continues it), ``train_log.jsonl``,
``splits.json`` (a copy of the dataset's) and, at the end, ``model.pt``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from ...errors import InputError
from ...io import atomic_path, write_json_atomic
from ...options import ConfigError, check_fields
from ...progress import Progress
from ..models.resnet2d import CONFIGS_2D, resnet2d
from ..models.resnet3d import CONFIGS as CONFIGS_3D
from ..models.resnet3d import resnet3d
from ..runlog import keep_log_until
from ..segmentation.data import VoxelScene
from .metrics import classification_metrics, topk_correct
from .samples import (
    FEATURES_3D,
    Augment2dConfig,
    Augment3dConfig,
    ImageView,
    augment_image,
    background_swap,
    center_crop,
    in_channels,
    to_tensor,
    voxel_batch,
)

DEFAULT_MODEL = {"3d": "ResNet14", "2d": "resnet18"}
CHECKPOINT_FORMAT = "perfception-classification-checkpoint"
MODEL_FORMAT = "perfception-classification-model"


@dataclass(frozen=True)
class ClassifyConfig:
    """Every option of a classification run.

    Attributes:
        task: 3d (voxels) or 2d (renders).
        model: the network (3d: ResNet14/18/34/50/101; 2d: resnet18/34/50/101/152,
            resnext50_32x4d, resnext101_32x8d, wide_resnet50_2, wide_resnet101_2);
            none: ResNet14 / resnet18.
        features: 3d: per-voxel input: none (ones), D, SH or SH+D.
        stride: 3d: keep every stride-th voxel coordinate on each axis (2 on
            a 256^3 grid gives the reference's 128^3).
        min_density: 3d: drop voxels below this density.
        bg_aug: 2d: probability of background augmentation.
        image_size: 2d: the network's input side (pixels).
        iterations: optimisation steps.
        batch_size: scenes (3d) or images (2d) per step.
        lr: initial learning rate.
        momentum: SGD momentum.
        weight_decay: SGD weight decay (2d: not on biases and batch norms).
        warmup: share of the iterations with a linear warm-up (the paper's 2D
            recipe; 3D too: at 0.1 from the first step, 3D runs on the
            synthetic bench jumped to a loss of 230 and never recovered).
        label_smoothing: 2d: cross-entropy label smoothing.
        augment3d: the 3d augmentations.
        augment2d: the 2d augmentations.
        seed: seeds draws, augmentation and initialisation.
        checkpoint_every: iterations between checkpoints.
        device: cpu or cuda.
        class_names: the classes (set from the dataset when training).
    """

    task: Literal["3d", "2d"] = "3d"
    model: str | None = None
    features: Literal["none", "D", "SH", "SH+D"] = "SH+D"
    stride: int = 1
    min_density: float = 0.0
    bg_aug: float = 0.5
    image_size: int = 64
    iterations: int = 1000
    batch_size: int = 8
    lr: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    warmup: float = 0.05
    label_smoothing: float = 0.005
    augment3d: Augment3dConfig = field(default_factory=Augment3dConfig)
    augment2d: Augment2dConfig = field(default_factory=Augment2dConfig)
    seed: int = 0
    checkpoint_every: int = 100
    device: str = "cpu"
    class_names: tuple = ()

    def __post_init__(self):
        check_fields(
            self,
            positive=("stride", "image_size", "iterations", "batch_size", "lr", "checkpoint_every"),
            nonnegative=("min_density", "momentum", "weight_decay", "seed"),
            fraction=("bg_aug", "warmup", "label_smoothing"),
        )
        known = CONFIGS_3D if self.task == "3d" else CONFIGS_2D
        if self.model is not None and self.model not in known:
            raise ConfigError("model", self.model, f"is not a {self.task} network", f"use one of {', '.join(known)}")
        if self.features not in FEATURES_3D:
            raise ConfigError("features", self.features, "unknown", f"use one of {', '.join(FEATURES_3D)}")

    @property
    def network(self) -> str:
        return self.model or DEFAULT_MODEL[self.task]

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    @staticmethod
    def from_json(d: dict) -> ClassifyConfig:
        d = {k: v for k, v in d.items() if k in {f.name for f in fields(ClassifyConfig)}}
        d["augment3d"] = Augment3dConfig(**{**d.get("augment3d", {}), "scale": tuple(d.get("augment3d", {}).get("scale", (0.9, 1.1)))})  # fmt: skip
        a2 = d.get("augment2d", {})
        d["augment2d"] = Augment2dConfig(**{**a2, **{k: tuple(a2[k]) for k in ("crop_scale", "crop_ratio") if k in a2}})
        d["class_names"] = tuple(d.get("class_names", ()))
        return ClassifyConfig(**d)


@dataclass
class Sample:
    """A training or test scene: its class and what the task reads of it
    (3d: ``voxels``; 2d: ``views``)."""

    id: str
    label: int
    voxels: VoxelScene | None = None
    views: list[ImageView] | None = None


def build_model(cfg: ClassifyConfig) -> torch.nn.Module:
    torch.manual_seed(cfg.seed)
    n = len(cfg.class_names)
    if n < 2:
        raise InputError(None, f"{n} class(es) in the training scenes", "a classifier needs at least 2 classes")
    if cfg.task == "3d":
        return resnet3d(cfg.network, in_channels(cfg.features), n, pool="avg").to(
            cfg.device
        )  # the reference: global average pooling
    return resnet2d(cfg.network, n, zero_init_residual=True).to(cfg.device)


def _param_groups(model: torch.nn.Module, cfg: ClassifyConfig) -> list:
    if cfg.task == "3d":
        return [{"params": list(model.parameters()), "weight_decay": cfg.weight_decay}]
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        (no_decay if p.ndim <= 1 else decay).append(p)  # biases and batch-norm scales/shifts
    return [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def lr_factor(it: int, cfg: ClassifyConfig) -> float:
    """The learning-rate multiplier at iteration ``it``: linear warm-up over
    ``warmup`` of the run, then cosine to 0."""
    warm = int(round(cfg.warmup * cfg.iterations))
    if it < warm:
        return (it + 1) / warm
    t = (it - warm) / max(1, cfg.iterations - warm)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


class ClassifierTrainer:
    """One training run on ``samples`` (the training split)."""

    def __init__(self, cfg: ClassifyConfig, samples: Sequence[Sample]):
        if not samples:
            raise InputError(None, "no training scene", "the dataset's train split is empty")
        self.cfg, self.samples = cfg, list(samples)
        self.model = build_model(cfg)
        self.opt = torch.optim.SGD(_param_groups(self.model, cfg), lr=cfg.lr, momentum=cfg.momentum)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda it: lr_factor(it, cfg))
        self.rng = np.random.default_rng(cfg.seed)
        self.iteration, self.seconds = 0, 0.0
        if cfg.task == "2d":
            self._views = [(i, j) for i, s in enumerate(self.samples) for j in range(len(s.views))]

    def batch(self) -> tuple:
        c = self.cfg
        if c.task == "3d":
            pick = self.rng.integers(0, len(self.samples), c.batch_size)
            x = voxel_batch([self.samples[i].voxels for i in pick], c.features, c.augment3d, self.rng, c.device)
            return x, torch.tensor([self.samples[i].label for i in pick], device=c.device)
        images, labels = [], []
        for k in self.rng.integers(0, len(self._views), c.batch_size):
            i, j = self._views[k]
            images.append(augment_image(self.image(i, j), c.image_size, c.augment2d, self.rng))
            labels.append(self.samples[i].label)
        return to_tensor(images, c.device), torch.tensor(labels, device=c.device)

    def image(self, i: int, j: int) -> np.ndarray:
        """View ``j`` of training scene ``i``, background-augmented with probability ``bg_aug``."""
        view = self.samples[i].views[j]
        if len(self.samples) > 1 and self.rng.uniform() < self.cfg.bg_aug:
            k = int(self.rng.integers(0, len(self.samples) - 1))
            k += k >= i  # another scene
            other = self.samples[k].views[int(self.rng.integers(0, len(self.samples[k].views)))]
            return background_swap(view, other, self.rng)
        return view.rgb

    def step(self) -> tuple[float, float]:
        self.model.train()
        t = time.perf_counter()
        x, y = self.batch()
        logits = self.model(x)
        smoothing = self.cfg.label_smoothing if self.cfg.task == "2d" else 0.0
        loss = F.cross_entropy(logits, y, label_smoothing=smoothing)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        self.iteration += 1
        self.seconds += time.perf_counter() - t
        acc = float((logits.argmax(1) == y).float().mean())
        return float(loss.detach()), acc

    def run(self, run_dir: Path | None = None, show_progress: bool = True, until: int | None = None) -> None:
        c = self.cfg
        until = c.iterations if until is None else min(until, c.iterations)
        bar = Progress(c.iterations, f"train {c.task}", enabled=show_progress, initial=self.iteration, log_every=5.0)
        running = None
        while self.iteration < until:
            loss, acc = self.step()
            running = acc if running is None else 0.9 * running + 0.1 * acc
            bar.update(postfix=f"loss {loss:.3f} acc {running * 100:.0f}%")
            if run_dir is not None:
                entry = {"iteration": self.iteration, "loss": loss, "acc": acc, "lr": self.sched.get_last_lr()[0]}
                with open(Path(run_dir) / "train_log.jsonl", "a") as f:
                    f.write(json.dumps(entry) + "\n")
                if self.iteration % c.checkpoint_every == 0 or self.iteration == until:
                    self.save(Path(run_dir) / "checkpoint.pt", CHECKPOINT_FORMAT)
        bar.close()

    def save(self, path: Path, fmt: str) -> None:
        state = {"format": fmt, "config": self.cfg.to_json(), "iteration": self.iteration, "seconds": self.seconds, "model": self.model.state_dict()}  # fmt: skip
        if fmt == CHECKPOINT_FORMAT:
            state.update(optimizer=self.opt.state_dict(), scheduler=self.sched.state_dict(), rng=self.rng.bit_generator.state)  # fmt: skip
        with atomic_path(path) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self, path: Path) -> None:
        state = _read(path, CHECKPOINT_FORMAT)
        if ClassifyConfig.from_json(state["config"]).to_json() != self.cfg.to_json():
            raise InputError(
                path, "was written with other training options", "resume with the same options, or delete it"
            )
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.rng.bit_generator.state = state["rng"]
        self.iteration, self.seconds = int(state["iteration"]), float(state["seconds"])


def _read(path: Path, fmt: str) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise InputError(path, f"cannot be read ({type(e).__name__})", "delete it and train again") from None
    if not isinstance(state, dict) or state.get("format") != fmt:
        raise InputError(path, f"is not a {fmt.replace('-', ' ')}", "point at a run folder of apps/classify.py train")
    return state


def train_run(
    run_dir: Path,
    cfg: ClassifyConfig,
    samples: Sequence[Sample],
    resume: bool = False,
    show_progress: bool = True,
    stop_after: int | None = None,
    extra: dict | None = None,
) -> ClassifierTrainer:
    """Train into ``run_dir`` (see the module docstring); ``stop_after``
    ends early with a checkpoint, as a crash would."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / "checkpoint.pt"
    if ckpt.exists() and not resume:
        raise InputError(ckpt, "a previous run's checkpoint is in the run folder", "pass --resume to continue it, or choose another --out")  # fmt: skip
    trainer = ClassifierTrainer(cfg, samples)
    if resume and ckpt.exists():
        trainer.load_checkpoint(ckpt)
        keep_log_until(run_dir / "train_log.jsonl", trainer.iteration)
    write_json_atomic(run_dir / "config.json", {**cfg.to_json(), **(extra or {})})
    until = None if stop_after is None else trainer.iteration + stop_after
    trainer.run(run_dir, show_progress, until)
    if trainer.iteration >= cfg.iterations:
        trainer.save(run_dir / "model.pt", MODEL_FORMAT)
    return trainer


def load_model(run_or_file: Path) -> tuple[torch.nn.Module, ClassifyConfig]:
    """(model in eval mode, config) of a finished run folder or ``model.pt``."""
    p = Path(run_or_file)
    p = p / "model.pt" if p.is_dir() else p
    if not p.is_file():
        raise InputError(p, "no trained model here", "train first (apps/classify.py train) and point at its run folder")
    state = _read(p, MODEL_FORMAT)
    cfg = ClassifyConfig.from_json(state["config"])
    model = build_model(replace(cfg, device="cpu"))
    model.load_state_dict(state["model"])
    return model.eval(), cfg


@torch.no_grad()
def sample_scores(model, cfg: ClassifyConfig, sample: Sample, images: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Class probabilities: (1, C) for a 3d sample; (V, C) for the 2d
    sample's views (or ``images``), centre-cropped, no augmentation."""
    model.eval()
    if cfg.task == "3d":
        x = voxel_batch([sample.voxels], cfg.features, Augment3dConfig(enabled=False), np.random.default_rng(0))
        return torch.softmax(model(x), 1).numpy()
    imgs = [center_crop(v.rgb, cfg.image_size) for v in sample.views] if images is None else [center_crop(i, cfg.image_size) for i in images]  # fmt: skip
    out = [torch.softmax(model(to_tensor(imgs[k : k + 32])), 1).numpy() for k in range(0, len(imgs), 32)]
    return np.concatenate(out)


def evaluate(model, cfg: ClassifyConfig, samples: Sequence[Sample]) -> dict:
    """Acc@1/5, per-class accuracy and the confusion matrix over every scene
    (3d) or every view (2d) of ``samples``, and each scene's Acc@1 (``per_scene``)."""
    scores, labels, per_scene = [], [], []
    for s in samples:
        p = sample_scores(model, cfg, s)
        scores.append(p)
        labels += [s.label] * len(p)
        per_scene.append({"scene": s.id, "label": cfg.class_names[s.label], "acc1": float(np.mean(p.argmax(1) == s.label))})  # fmt: skip
    metrics = classification_metrics(np.concatenate(scores), np.array(labels), cfg.class_names)
    return {**metrics, "per_scene": per_scene}


def top5(probabilities: np.ndarray, class_names: Sequence[str]) -> list[dict]:
    """The five most likely classes with their probabilities."""
    order = np.argsort(-probabilities, kind="stable")[:5]
    return [{"class": class_names[i], "score": float(probabilities[i])} for i in order]


__all__ = [
    "ClassifyConfig",
    "ClassifierTrainer",
    "Sample",
    "build_model",
    "evaluate",
    "load_model",
    "lr_factor",
    "sample_scores",
    "top5",
    "topk_correct",
    "train_run",
]
