"""Training data that does not have to fit in memory: scenes read when a
batch needs them and kept while they fit a byte budget, and batches made
ahead in ``torch.utils.data.DataLoader`` worker processes.

* :class:`SceneCache` is a sequence of scenes over a dataset's entries:
  ``cache[i]`` reads scene ``i`` (its ``read``) on first use and keeps it
  while the scenes held fit ``budget_bytes`` (least recently used leave
  first), so memory does not grow with the number of scenes.
* :class:`StepBatches` makes the batch of each step from the step number
  alone (the scenes it draws and their augmentation are seeded by (seed,
  step, position)), so worker processes can make them out of order, a
  resumed run makes the same ones, and each rank of a distributed run makes
  its share (:mod:`.distributed`). With ``workers`` > 0 the batches are made
  by that many processes, each with its own copy of the cache (a trainer
  gives each its share of the budget), ``prefetch`` batches ahead of the
  step that trains.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch


def scene_bytes(scene, _depth: int = 0) -> int:
    """The memory a scene's arrays and tensors hold (through its fields, lists
    and nested dataclasses: a classification sample's views, say)."""
    if isinstance(scene, np.ndarray):
        return int(scene.nbytes)
    if isinstance(scene, torch.Tensor):
        return scene.element_size() * scene.nelement()
    if _depth > 4:
        return 0
    if isinstance(scene, (list, tuple)):
        return sum(scene_bytes(x, _depth + 1) for x in scene)
    if hasattr(scene, "__dict__"):
        return sum(scene_bytes(v, _depth + 1) for v in vars(scene).values())
    return 0


@dataclass
class CacheStats:
    """What a cache did: reads (misses), hits, and the bytes held now and at most."""

    reads: int = 0
    hits: int = 0
    held_bytes: int = 0
    peak_bytes: int = 0


@dataclass
class SceneCache(Sequence):
    """Scenes ``read(entry)`` on first use, kept while they fit ``budget_bytes``
    (the last one read is always kept, however large)."""

    entries: Sequence
    read: Callable
    budget_bytes: int = 2 << 30
    stats: CacheStats = field(default_factory=CacheStats)
    _held: OrderedDict = field(default_factory=OrderedDict, repr=False)

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if i in self._held:
            self._held.move_to_end(i)
            self.stats.hits += 1
            return self._held[i][0]
        scene = self.read(self.entries[i])
        size = scene_bytes(scene)
        self._held[i] = (scene, size)
        self.stats.reads += 1
        self.stats.held_bytes += size
        while self.stats.held_bytes > self.budget_bytes and len(self._held) > 1:
            _, (_, dropped) = self._held.popitem(last=False)
            self.stats.held_bytes -= dropped
        self.stats.peak_bytes = max(self.stats.peak_bytes, self.stats.held_bytes)
        return scene


def _as_is(x):
    return x


class StepBatches(torch.utils.data.IterableDataset):
    """The batches of steps ``start .. stop - 1``, in order: ``make(step)``
    each, in this process or in the DataLoader's workers (round robin keeps
    the order)."""

    def __init__(self, make: Callable[[int], object], start: int, stop: int):
        super().__init__()
        self.make, self.start, self.stop = make, start, stop

    def __iter__(self) -> Iterator:
        info = torch.utils.data.get_worker_info()
        first, every = (0, 1) if info is None else (info.id, info.num_workers)
        for step in range(self.start + first, self.stop, every):
            yield self.make(step)


def step_batches(make: Callable[[int], object], start: int, stop: int, workers: int = 0, prefetch: int = 2):
    """An iterator over the batches of steps ``start .. stop - 1`` (see the module docstring)."""
    data = StepBatches(make, start, stop)
    if workers <= 0:
        return iter(data)
    loader = torch.utils.data.DataLoader(
        data,
        batch_size=None,
        collate_fn=_as_is,
        num_workers=workers,
        prefetch_factor=max(1, prefetch),
        persistent_workers=False,
        worker_init_fn=_one_thread,
    )
    return iter(loader)


def _one_thread(_worker: int) -> None:
    # a worker augments and voxelises; the training process keeps the cores
    torch.set_num_threads(1)


def step_rng(seed: int, step: int) -> np.random.Generator:
    """The generator that draws a step's global batch (every rank alike)."""
    return np.random.default_rng([seed, step, 2**31 - 1])


def draw(seed: int, step: int, n: int, batch_size: int) -> np.ndarray:
    """The indices (of ``n``) a step's global batch draws."""
    return step_rng(seed, step).integers(0, n, batch_size)


__all__ = ["CacheStats", "SceneCache", "StepBatches", "draw", "scene_bytes", "step_batches", "step_rng"]
