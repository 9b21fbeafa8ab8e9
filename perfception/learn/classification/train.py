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
``run.checkpoint_every`` steps; resume continues it), ``train_log.jsonl``,
``splits.json`` (a copy of the dataset's) and, at the end, ``model.pt``.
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
from ...options import ConfigError, fraction, nonnegative, positive
from ..augment import CLASSIFICATION_AUGMENT, NO_AUGMENT, Augment2dConfig, AugmentConfig, augment_image, center_crop
from ..config import SgdConfig, TrainerConfig, TrainRunConfig
from ..distributed import Ranks
from ..loading import draw
from ..models.resnet2d import CONFIGS_2D, resnet2d
from ..models.resnet3d import CONFIGS as CONFIGS_3D
from ..models.resnet3d import resnet3d
from ..segmentation.data import VoxelScene
from ..sparse import SparseTensor
from ..training import SgdTrainer, load_trained, model_device, train_in_folder
from .metrics import classification_metrics, topk_correct
from .samples import FEATURES_3D, ImageView, background_swap, in_channels, to_tensor, voxel_arrays, voxel_batch

DEFAULT_MODEL = {"3d": "ResNet14", "2d": "resnet18"}
CHECKPOINT_FORMAT = "perfception-classification-checkpoint"
MODEL_FORMAT = "perfception-classification-model"


@dataclass(frozen=True)
class ClassifyConfig(TrainerConfig):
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
        label_smoothing: 2d: cross-entropy label smoothing.
        augment3d: the 3d augmentations.
        augment2d: the 2d augmentations.
        class_names: the classes (set from the dataset when training).
        optim: SGD and its schedule (2d: no weight decay on biases and batch
            norms; the warm-up is the paper's 2D recipe, 3D too: at 0.1 from
            the first step, 3D runs on the synthetic bench jumped to a loss
            of 230 and never recovered).
        run: checkpoints, seed and device.
    """

    task: Literal["3d", "2d"] = "3d"
    model: str | None = None
    features: Literal["none", "D", "SH", "SH+D"] = "SH+D"
    stride: int = positive(1)
    min_density: float = nonnegative(0.0)
    bg_aug: float = fraction(0.5)
    image_size: int = positive(64)
    label_smoothing: float = fraction(0.005)
    augment3d: AugmentConfig = CLASSIFICATION_AUGMENT
    augment2d: Augment2dConfig = Augment2dConfig()
    class_names: tuple = ()
    optim: SgdConfig = SgdConfig(batch_size=8, warmup=0.05)
    run: TrainRunConfig = TrainRunConfig()

    def __post_init__(self):
        super().__post_init__()
        known = CONFIGS_3D if self.task == "3d" else CONFIGS_2D
        if self.model is not None and self.model not in known:
            raise ConfigError("model", self.model, f"is not a {self.task} network", f"use one of {', '.join(known)}")
        if self.features not in FEATURES_3D:
            raise ConfigError("features", self.features, "unknown", f"use one of {', '.join(FEATURES_3D)}")

    @property
    def network(self) -> str:
        return self.model or DEFAULT_MODEL[self.task]


@dataclass
class Sample:
    """A training or test scene: its class and what the task reads of it
    (3d: ``voxels``; 2d: ``views``)."""

    id: str
    label: int
    voxels: VoxelScene | None = None
    views: list[ImageView] | None = None


def build_model(cfg: ClassifyConfig) -> torch.nn.Module:
    torch.manual_seed(cfg.run.seed)
    n = len(cfg.class_names)
    if n < 2:
        raise InputError(None, f"{n} class(es) in the training scenes", "a classifier needs at least 2 classes")
    if cfg.task == "3d":  # the reference: global average pooling
        net = resnet3d(cfg.network, in_channels(cfg.features), n, pool="avg")
    else:
        net = resnet2d(cfg.network, n, zero_init_residual=True)
    return net.to(cfg.run.device, cfg.run.torch_dtype)


@dataclass
class ClassBatch:
    """One step's inputs as arrays (made in a DataLoader worker, or here):
    3d: ``coords`` (N, 4) and ``feats`` (N, C) of the sparse batch, and the
    head's dropout seeds per position; 2d: ``images`` (B, S, S, 3) in [0, 1]."""

    labels: np.ndarray
    coords: torch.Tensor | None = None
    feats: torch.Tensor | None = None
    seeds: list | None = None
    images: np.ndarray | None = None

    def inputs(self, device, dtype: torch.dtype):
        if self.images is not None:
            return to_tensor(self.images, device, dtype)
        return SparseTensor.from_coords(self.coords.to(device), self.feats.to(device, dtype))


class ClassifierTrainer(SgdTrainer):
    """One training run on ``samples`` (the training split; see :mod:`..training`).

    A step draws ``batch_size`` scenes uniformly (:func:`..loading.draw`, from
    the step alone, so workers and ranks make it alike and a resumed run
    makes the same batch); 2d then draws one view of each scene (the paper's
    uniform draw over images when every scene has as many views, as built
    and prepared scenes have)."""

    program = "classify train"
    checkpoint_format = CHECKPOINT_FORMAT
    model_format = MODEL_FORMAT
    _running_acc = None

    def postfix(self, entry: dict) -> str:
        acc = entry["acc"] if self._running_acc is None else 0.9 * self._running_acc + 0.1 * entry["acc"]
        self._running_acc = acc
        return f"loss {entry['loss']:.3f} acc {acc * 100:.0f}%"

    def __init__(self, cfg: ClassifyConfig, samples: Sequence[Sample], ranks: Ranks = Ranks(), workers: int = 0):
        """``samples``: a list, or a :class:`..loading.SceneCache` of them
        (read as batches need them); ``workers``: DataLoader processes making
        the batches ahead (0: this process)."""
        if not len(samples):
            raise InputError(None, "no training scene", "the dataset's train split is empty")
        self.samples = self.hold(samples, workers)
        super().__init__(cfg, build_model(cfg), ranks)

    def param_groups(self) -> list:
        """2d: no weight decay on biases and batch-norm scales and shifts."""
        if self.cfg.task == "3d":
            return super().param_groups()
        decay, no_decay = [], []
        for p in self.model.parameters():
            (no_decay if p.ndim <= 1 else decay).append(p)
        return [
            {"params": decay, "weight_decay": self.cfg.optim.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]

    def batch_arrays(self, step: int) -> ClassBatch:
        """This rank's share of step ``step``'s global batch (all of it on one rank), from the step alone."""
        c = self.cfg
        mine = self.share(draw(c.run.seed, step, len(self.samples), c.optim.batch_size), step)
        samples = [(g, self.samples[i], i) for g, i in mine]
        labels = np.array([s.label for _, s, _ in samples], np.int64)
        if c.task == "3d":
            # the head's dropout, like the augmentation, drawn per batch position
            seeds = [int(g.integers(2**62)) for g, _, _ in samples]
            coords, feats = voxel_arrays(
                [s.voxels for _, s, _ in samples], c.features, c.augment3d, [g for g, *_ in samples]
            )
            return ClassBatch(labels, coords, feats, seeds)
        images = [
            augment_image(self.image(i, int(g.integers(len(s.views))), g), c.image_size, c.augment2d, g)
            for g, s, i in samples
        ]
        return ClassBatch(labels, images=np.stack(images))

    def image(self, i: int, j: int, rng: np.random.Generator) -> np.ndarray:
        """View ``j`` of training scene ``i``, background-augmented with probability ``bg_aug``."""
        view = self.samples[i].views[j]
        if len(self.samples) > 1 and rng.uniform() < self.cfg.bg_aug:
            k = int(rng.integers(0, len(self.samples) - 1))
            k += k >= i  # another scene
            views = self.samples[k].views
            return background_swap(view, views[int(rng.integers(0, len(views)))], rng)
        return view.rgb

    def train_step(self) -> dict:
        c = self.cfg
        batch = self.next_batch()
        if batch.seeds is not None:
            self.model.dropout.seeds = batch.seeds
        logits = self.model(batch.inputs(c.run.device, c.run.torch_dtype))
        y = torch.from_numpy(batch.labels).to(logits.device)
        smoothing = c.label_smoothing if c.task == "2d" else 0.0
        # the mean over the global batch, whichever rank holds each sample
        local = F.cross_entropy(logits, y, label_smoothing=smoothing, reduction="sum")
        loss, logged = self.ranks.global_mean(local, len(y))
        self.optimise(loss)
        correct = self.ranks.all_sum(torch.tensor(float((logits.argmax(1) == y).sum())))
        return {"loss": logged, "acc": float(correct) / c.optim.batch_size}


def train_run(
    run_dir: Path,
    cfg: ClassifyConfig,
    samples: Sequence[Sample],
    resume: bool = False,
    show_progress: bool = True,
    extra: dict | None = None,
    inputs=(),
    ranks: Ranks = Ranks(),
    workers: int = 0,
) -> ClassifierTrainer:
    """Train into ``run_dir`` (see :func:`..training.train_in_folder`); this rank's trainer, of ``ranks``."""
    trainer = ClassifierTrainer(cfg, samples, ranks, workers)
    return train_in_folder(run_dir, trainer, resume, show_progress, extra=extra, inputs=inputs)


def load_model(run_or_file: Path) -> tuple[torch.nn.Module, ClassifyConfig]:
    """(model in eval mode, config) of a finished run folder or ``model.pt``."""
    return load_trained(run_or_file, MODEL_FORMAT, ClassifyConfig, build_model, "apps/classify.py")


@torch.no_grad()
def sample_scores(model, cfg: ClassifyConfig, sample: Sample, images: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Class probabilities: (1, C) for a 3d sample; (V, C) for the 2d
    sample's views (or ``images``), centre-cropped, no augmentation."""
    model.eval()
    device = model_device(model)
    dtype = next(model.parameters()).dtype
    with torch.no_grad():
        if cfg.task == "3d":
            x = voxel_batch([sample.voxels], cfg.features, NO_AUGMENT, np.random.default_rng(0), device, dtype)
            return torch.softmax(model(x), 1).cpu().numpy()
        imgs = (
            [center_crop(v.rgb, cfg.image_size) for v in sample.views]
            if images is None
            else [center_crop(i, cfg.image_size) for i in images]
        )
        out = [
            torch.softmax(model(to_tensor(imgs[k : k + 32], device, dtype)), 1).cpu().numpy()
            for k in range(0, len(imgs), 32)
        ]
    return np.concatenate(out)


def evaluate(model, cfg: ClassifyConfig, samples: Sequence[Sample]) -> dict:
    """Acc@1/5, per-class accuracy and the confusion matrix over every scene
    (3d) or every view (2d) of ``samples``, and each scene's Acc@1 (``per_scene``)."""
    scores, labels, per_scene = [], [], []
    for s in samples:
        p = sample_scores(model, cfg, s)
        scores.append(p)
        labels += [s.label] * len(p)
        per_scene.append(
            {"scene": s.id, "label": cfg.class_names[s.label], "acc1": float(np.mean(p.argmax(1) == s.label))}
        )
    metrics = classification_metrics(np.concatenate(scores), np.array(labels), cfg.class_names)
    return {**metrics, "per_scene": per_scene}


def top5(probabilities: np.ndarray, class_names: Sequence[str]) -> list[dict]:
    """The five most likely classes with their probabilities."""
    order = np.argsort(-probabilities, kind="stable")[:5]
    return [{"class": class_names[i], "score": float(probabilities[i])} for i in order]


__all__ = [
    "ClassifyConfig",
    "ClassBatch",
    "ClassifierTrainer",
    "Sample",
    "build_model",
    "evaluate",
    "load_model",
    "sample_scores",
    "top5",
    "topk_correct",
    "train_run",
]
