"""The options both trainers share: SGD with its schedule (:class:`SgdConfig`)
and the run's (:class:`TrainRunConfig`); a trainer's config nests them as
``optim`` and ``run``, and :data:`SHORT_NAMES` gives each its flat name
(``--lr`` for ``--optim.lr``; the flat names older files were written with)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from ..options import JsonConfig, apply_overrides, fraction, nest, nonnegative, positive, short_names
from ..run.config import RunConfig


@dataclass(frozen=True)
class SgdConfig(JsonConfig):
    """SGD with momentum, a linear warm-up, then cosine annealing to 0.

    Attributes:
        steps: optimisation steps.
        batch_size: scenes (or images) per step.
        lr: initial learning rate.
        momentum: SGD momentum.
        weight_decay: SGD weight decay.
        warmup: share of the steps with a linear warm-up from 0 (0: none).
    """

    steps: int = positive(1000)
    batch_size: int = positive(2)
    lr: float = positive(0.1)
    momentum: float = nonnegative(0.9)
    weight_decay: float = nonnegative(1e-4)
    warmup: float = fraction(0.0)

    def lr_factor(self, step: int) -> float:
        """The learning-rate multiplier at step ``step`` (from 0): linear
        warm-up over ``warmup`` of the run, then cosine to 0."""
        warm = int(round(self.warmup * self.steps))
        if step < warm:
            return (step + 1) / warm
        t = (step - warm) / max(1, self.steps - warm)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


@dataclass(frozen=True)
class TrainRunConfig(RunConfig):
    """A training run's own options beside the shared ones.

    Attributes:
        seed: seeds the scene draws, augmentation and initialisation.
        keep_freed_memory: keep the memory each step frees for the next
            (glibc; see :mod:`perfception.learn.allocator`): fewer page
            faults per step on the CPU, the peak staying reserved.
        dtype: the network's and the batches' floats (float64 for checks
            against a reference).
    """

    keep_freed_memory: bool = True
    dtype: Literal["float32", "float64"] = "float32"

    @property
    def torch_dtype(self) -> torch.dtype:
        return torch.float64 if self.dtype == "float64" else torch.float32


#: each nested option's flat name: its short flag, and the name a config
#: file written before the options were nested gives it
SHORT_NAMES = short_names({"optim": SgdConfig, "run": TrainRunConfig})
SHORT_FLAGS = {dotted: short for short, dotted in SHORT_NAMES.items()}
_OLD_NAMES = {**SHORT_NAMES, "iterations": "optim.steps"}


class TrainerConfig(JsonConfig):
    """What a trainer's config adds to :class:`JsonConfig`: old flat files
    read, and :meth:`with_options` by flat or dotted names."""

    @classmethod
    def from_json(cls, data: dict):
        return super().from_json(nest(data, _OLD_NAMES) if isinstance(data, dict) else data)

    def with_options(self, **options):
        """This config with ``options`` (flat names as :data:`SHORT_NAMES`,
        or nested dicts) replaced."""
        return apply_overrides(self, nest(options, SHORT_NAMES))
