"""Where everything of a dataset folder lives.

::

    DATASET/
      dataset.json        the index: done scenes, labels, class names, splits, build config, versions
      stats.json stats.md psnr.png seconds.png
      status.jsonl        one line per finished attempt (see :mod:`.status`)
      manifest.jsonl      the scenes the builder was given (the last run's, all shards)
      scenes/<id>/        scene.npz metrics.json config.json build.json renders/ [labels.npz] [poses/]
      work/<id>/          init/ fit/ (checkpoint) while a scene is being built
      logs/<id>.log       each attempt's log, appended
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class DatasetLayout:
    """The paths of a dataset folder (nothing is created)."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def index(self) -> Path:
        return self.root / "dataset.json"

    @property
    def status(self) -> Path:
        return self.root / "status.jsonl"

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.jsonl"

    @property
    def scenes(self) -> Path:
        return self.root / "scenes"

    def scene(self, sid: str) -> Path:
        return self.scenes / sid

    def work(self, sid: str) -> Path:
        return self.root / "work" / sid

    def log(self, sid: str) -> Path:
        return self.root / "logs" / f"{sid}.log"
