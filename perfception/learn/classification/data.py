"""A classification dataset: the scenes of a dataset folder (through
:func:`perfception.dataset.index.open_dataset`), their classes, the shared
splits, and the :class:`~.train.Sample` each task reads.

Images come from the scenes' random-pose renders (``renders``) or, where
the dataset knows the capture a scene was fitted from, its original photos
(``photos``: the paper's cross table trains on one and tests on the other).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ...dataset.index import Dataset, DatasetScene, open_dataset
from ...dataset.splits import ALL, SPLITS, read_split_file, scene_key
from ...errors import InputError
from ...progress import Progress
from ..loading import SceneCache
from .samples import ImageView, object_voxels, render_views
from .splits import load_or_make_splits
from .train import ClassifyConfig, Sample

Source = Literal["renders", "photos"]


@dataclass(frozen=True)
class ClassificationSet:
    """A dataset's scenes with classes and splits."""

    dataset: Dataset
    class_names: tuple[str, ...]
    splits: dict
    #: where the splits are kept (the dataset's splits.json; a release's in its cache)
    splits_file: Path | None = None

    def scenes(self, split: str) -> list[DatasetScene]:
        """The scenes of ``split`` (``all``: of every split)."""
        ids = {i for s in SPLITS for i in self.splits.get(s, ())} if split == ALL else set(self.splits[split])
        return [s for s in self.dataset.scenes if s.id in ids]


def open_classification(
    path, seed: int = 0, labels_csv=None, splits_file: Path | None = None, cache=None, user_splits=None
) -> ClassificationSet:
    """The dataset in ``path`` with its ``splits.json`` (made on first use:
    the manifest's splits when every scene has one, else 80/10/10 per class;
    a released dataset's goes in its cache, never into the release), or the
    splits of the user's file ``user_splits``
    (:func:`perfception.dataset.splits.read_split_file`, nothing written)."""
    ds = open_dataset(path, labels_csv, cache=cache)
    if user_splits is not None:
        given = read_split_file(Path(user_splits))
        members = {s: sorted(x.id for x in ds.scenes if scene_key(x.id) in given.names(s)) for s in SPLITS}
        return ClassificationSet(ds, tuple(sorted({s.label for s in ds.scenes})), members, Path(user_splits))
    release = ds.info.get("source") == "release"
    if release:
        Path(ds.info["cache"]).mkdir(parents=True, exist_ok=True)
    splits_file = splits_file or (Path(ds.info["cache"]) if release else ds.root) / "splits.json"
    unlabelled = [s.id for s in ds.scenes if s.label is None]
    if unlabelled:
        raise InputError(
            ds.root,
            f"{len(unlabelled)} scene(s) have no label ({', '.join(unlabelled[:5])})",
            "give every scene a label: the manifest's label column, or a labels.csv of scene,label rows",
        )
    splits = load_or_make_splits(
        splits_file,
        [s.id for s in ds.scenes],
        [s.label for s in ds.scenes],
        seed,
        [s.split for s in ds.scenes],
    )
    return ClassificationSet(ds, tuple(sorted({s.label for s in ds.scenes})), splits, splits_file)


@dataclass(frozen=True)
class SampleEntry:
    """A scene of a split as its task reads it, not read yet (what
    :func:`lazy_samples`' cache holds; :func:`read_sample` reads it).

    Attributes:
        scene: the dataset's scene.
        label: its class number.
        task: 3d (voxels) or 2d (images).
        source: 2d: renders (its random-pose renders) or photos (its capture).
        stride, min_density: 3d: the voxels kept (:func:`.samples.object_voxels`).
        image_size: 2d photos: their shorter side (pixels).
    """

    scene: DatasetScene
    label: int
    task: str = "3d"
    source: Source = "renders"
    stride: int = 1
    min_density: float = 0.0
    image_size: int = 64

    def where(self) -> Path:
        """Where the scene comes from (the released folder, or its scene file), not reading it."""
        return Path(self.scene.source) if self.scene.source is not None else self.scene.path

    def view_count(self) -> int:
        """2d: the images the scene gives (its renders are counted, not read)."""
        if self.source == "renders":
            poses = self.scene.poses_folder
            return len(list(poses.glob("random_[0-9][0-9][0-9][0-9].png"))) if poses is not None else 0
        return len(read_sample(self).views or ())


def read_sample(entry: SampleEntry) -> Sample:
    """The scene of ``entry`` as its task's :class:`.train.Sample` (3d: voxels; 2d: views)."""
    s = entry.scene
    if entry.task == "3d":
        return Sample(s.id, entry.label, voxels=object_voxels(s.scene_file, entry.stride, entry.min_density, s.id))
    if entry.source == "photos":
        return Sample(s.id, entry.label, views=photo_views(s, entry.image_size))
    return Sample(s.id, entry.label, views=render_views(s.poses_folder, s.scene_file))


def sample_entries(cset: ClassificationSet, split: str, cfg: ClassifyConfig, source: Source = "renders") -> list:
    """The split's scenes as :class:`SampleEntry`, none of them read."""
    return [
        SampleEntry(s, cset.class_names.index(s.label), cfg.task, source, cfg.stride, cfg.min_density, cfg.image_size)
        for s in cset.scenes(split)
    ]


def lazy_samples(
    cset: ClassificationSet, split: str, cfg: ClassifyConfig, source: Source = "renders", budget_bytes: int = 2 << 30
) -> SceneCache:
    """The split's samples as a :class:`~..loading.SceneCache`: each read when
    first needed, kept while they fit ``budget_bytes``."""
    return SceneCache(sample_entries(cset, split, cfg, source), read_sample, budget_bytes)


def load_samples(
    cset: ClassificationSet, split: str, cfg: ClassifyConfig, source: Source = "renders", show_progress: bool = False
) -> list[Sample]:
    """The split's scenes as samples of ``cfg.task``, all read now (3d: voxels; 2d: ``source`` images)."""
    entries = sample_entries(cset, split, cfg, source)
    bar = Progress(len(entries), f"loading {split} scenes", enabled=show_progress)
    out = []
    for e in entries:
        out.append(read_sample(e))
        bar.update()
    bar.close()
    return out


def photo_views(scene: DatasetScene, size: int) -> list[ImageView]:
    """The original photos of a scene (its capture), shorter side ``size``."""
    import cv2

    from ...geometry.readers import open_scene

    if scene.source is None or not Path(scene.source).exists():
        raise InputError(
            scene.folder,
            "the dataset does not know (or no longer has) the photos this scene was fitted from",
            "test on renders, or build the dataset where its captures are",
        )
    views = []
    for frame in open_scene(scene.source):
        img = frame.color.astype(np.float32) / 255
        if frame.alpha is not None:  # transparent captures over white, as they were fitted
            img = img * frame.alpha[..., None] + (1 - frame.alpha[..., None])
        h, w = img.shape[:2]
        s = size / min(h, w)
        views.append(
            ImageView(cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA))
        )
    return views
