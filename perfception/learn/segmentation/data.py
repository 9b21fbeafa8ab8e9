"""Segmentation samples: labelled voxels with features, from fitted scenes
or from labelled point clouds.

A dataset is a folder; each entry is one scene:

* a folder with ``scene.npz`` (from ``apps/fit.py``) and ``labels.npz``
  (from ``apps/segment.py label``): Plenoxel voxels at the grid's resolution;
* a folder or file with a labelled cloud (``*.labels.ply`` or ``.npz``),
  voxelised at ``voxel_size`` metres (labels by majority, colours averaged).

Feature modes (``features``) and their normalisation:

=========  ========  ==========================================================
mode       channels  values
=========  ========  ==========================================================
``none``   1         the constant 1 (geometry only)
``D``      1         ``log1p(max(sigma, 0)) / 4`` (densities 0-150 -> about 0-1.25)
``SH``     27        the SH coefficients as stored (dequantised), divided by 2
``SH+D``   28        ``SH`` then ``D``
``RGB``    3         colour / 255 - 0.5 (clouds); fitted scenes use their
                     view-independent (DC) colour
=========  ========  ==========================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...dataset.index import DatasetScene
from ...dataset.splits import ALL, Splits, resolve_splits
from ...errors import InputError
from ...geometry.classes import IGNORE_LABEL, SCANNET20_NAMES
from ...geometry.labels import read_labelled_cloud, read_voxel_labels, train_labels

FEATURE_MODES = {"none": 1, "D": 1, "SH": 27, "SH+D": 28, "RGB": 3}
SH_C0 = 0.28209479177387814


@dataclass
class VoxelScene:
    """One scene's voxels.

    Attributes:
        name: for reports.
        centers: (N, 3) float64 voxel centres in world metres.
        voxel_size: voxel edge in metres.
        labels: (N,) int64 train labels (255 ignored), or None.
        density: (N,) raw Plenoxel density, or None (clouds).
        sh: (N, 27) SH coefficients, or None (clouds).
        rgb: (N, 3) uint8 colour, or None.
        source: where it came from.
    """

    name: str
    centers: np.ndarray
    voxel_size: float
    labels: np.ndarray | None = None
    density: np.ndarray | None = None
    sh: np.ndarray | None = None
    rgb: np.ndarray | None = None
    source: Path | None = None

    def __len__(self) -> int:
        return len(self.centers)

    def features(self, mode: str) -> np.ndarray:
        """(N, C) float32 features for a mode (see the module docstring)."""
        if mode not in FEATURE_MODES:
            raise InputError(None, f"unknown feature mode {mode!r}", f"choose one of {', '.join(FEATURE_MODES)}")
        n = len(self)
        if mode == "none":
            return np.ones((n, 1), np.float32)
        if mode == "RGB":
            if self.rgb is not None:
                return (self.rgb.astype(np.float32) / 255.0 - 0.5).reshape(n, 3)
            if self.sh is not None:
                return np.clip(self.sh[:, 0::9] * SH_C0, -0.5, 0.5).astype(np.float32)
            raise InputError(self.source, "has no colour for the RGB feature mode", "use ${features} none")
        if self.density is None or self.sh is None:
            raise InputError(
                self.source,
                f"feature mode {mode!r} needs Plenoxel voxels (density and SH); this is a point cloud",
                "fit the scene first, or use ${features} none / RGB",
            )
        d = (np.log1p(np.maximum(self.density, 0.0)) / 4.0).astype(np.float32)[:, None]
        sh = (self.sh / 2.0).astype(np.float32)
        return {"D": d, "SH": sh, "SH+D": np.concatenate([sh, d], 1)}[mode]


def scene_from_fit(
    folder: Path, labels_file: Path | None = None, min_density: float = 0.0, load_labels: bool = True
) -> VoxelScene:
    """The voxels of a fitted scene (``folder/scene.npz``, or a scene file
    itself) and, when ``load_labels`` and present, their labels
    (``labels_file``, default ``labels.npz`` beside the scene file)."""
    from ...radiance.formats.scene_file import load_scene

    path = Path(folder)
    scene_file = path if path.suffix == ".npz" else path / "scene.npz"
    folder = scene_file.parent
    sf = load_scene(scene_file)
    g = sf.grid
    keep = (g.density >= min_density).numpy() if min_density > 0 else np.ones(g.num_voxels, bool)
    centers = g.normalization.grid_points_to_world(g.coords.numpy(), g.resolution)
    labels = None
    lf = Path(labels_file) if labels_file is not None else folder / "labels.npz"
    if load_labels and lf.is_file():
        labels = read_voxel_labels(lf, g.num_voxels)
    scene = VoxelScene(
        folder.name,
        centers,
        g.normalization.voxel_size(g.resolution),
        labels,
        g.density.numpy().astype(np.float32),
        g.sh.numpy().astype(np.float32),
        None,
        folder,
    )
    return subset(scene, keep)


def subset(scene: VoxelScene, keep: np.ndarray) -> VoxelScene:
    pick = lambda a: None if a is None else a[keep]
    return replace(
        scene,
        centers=scene.centers[keep],
        labels=pick(scene.labels),
        density=pick(scene.density),
        sh=pick(scene.sh),
        rgb=pick(scene.rgb),
    )


def scene_from_cloud(path: Path, voxel_size: float, class_names: Sequence[str] = SCANNET20_NAMES) -> VoxelScene:
    """A labelled cloud voxelised at ``voxel_size`` metres."""
    cloud = read_labelled_cloud(path)
    labels = train_labels(cloud, class_names)
    return voxelize_cloud(
        Path(path).stem.replace(".labels", ""), cloud.points, labels, cloud.colors, voxel_size, Path(path)
    )


def voxelize_cloud(name, points, labels, colors, voxel_size, source=None) -> VoxelScene:
    import torch

    from ..sparse.voxelize import voxelize

    pts = torch.from_numpy(np.asarray(points, np.float64))
    feats = None if colors is None else torch.from_numpy(colors.astype(np.float64))
    v = voxelize(pts, voxel_size, feats, None if labels is None else torch.from_numpy(labels))
    centers = (v.coords[:, 1:].numpy().astype(np.float64) + 0.5) * voxel_size
    rgb = None if v.feats is None else np.clip(np.round(v.feats.numpy()), 0, 255).astype(np.uint8)
    lab = None if v.labels is None else v.labels.numpy()
    if len(centers) == 0:
        raise InputError(source, "the scene has no points", "pass a non-empty cloud")
    return VoxelScene(name, centers, float(voxel_size), lab, None, None, rgb, source)


@dataclass(frozen=True)
class DatasetEntry:
    """One scene of a segmentation dataset, not read yet: ``kind`` ``fit`` (a
    fitted scene's folder) or ``cloud`` (a labelled cloud's file), its
    ``name`` and its own ``split`` (a builder dataset's), or None."""

    kind: str
    name: str
    split: str | None = None
    path: Path | None = None
    #: a dataset index's scene (a release's is converted when :meth:`location` is first read)
    scene: DatasetScene | None = field(default=None, compare=False, repr=False)

    def location(self) -> Path:
        """The scene's folder or cloud file (a released scene converted first)."""
        return self.scene.folder if self.scene is not None else self.path

    def where(self) -> Path:
        """Where the scene is or will be, converting nothing."""
        return self.scene.path.parent if self.scene is not None else self.path


def discover(dataset: Path, scannet=None, cache=None) -> list[DatasetEntry]:
    """The scene entries of a dataset folder. A builder's dataset
    (``dataset.json``) and a released PeRFception dataset are read through
    :func:`perfception.dataset.index.open_dataset` (a release's scenes
    converted into ``cache`` when first opened, labelled from the ScanNet
    meshes under ``scannet``); a plain folder holds fitted scenes
    (``*/scene.npz``) or labelled clouds."""
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise InputError(dataset, "the dataset folder is missing", "pass a folder of fitted scenes or labelled clouds")
    from ...dataset.release import release_folders

    if (dataset / "dataset.json").is_file() or release_folders(dataset):
        from ...dataset.index import open_dataset

        scenes = open_dataset(dataset, scannet=scannet, cache=cache).scenes
        return [DatasetEntry("fit", s.id, s.split, scene=s) for s in scenes]
    entries = []
    for p in sorted(dataset.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_dir() and (p / "scene.npz").is_file():
            entries.append(DatasetEntry("fit", p.name, path=p))
        elif p.is_dir():
            clouds = sorted(list(p.glob("*.labels.ply")) + list(p.glob("*labels*.npz")))
            if clouds:
                entries.append(DatasetEntry("cloud", p.name, path=clouds[0]))
        elif p.suffix.lower() in (".ply", ".npz") and "labels" in p.name:
            entries.append(DatasetEntry("cloud", p.name.split(".")[0], path=p))
    if not entries:
        raise InputError(
            dataset,
            "holds no scene (no */scene.npz and no *.labels.ply / *labels*.npz)",
            "fit and label scenes into it, or copy labelled clouds there",
        )
    return entries


@dataclass(frozen=True)
class SplitSelection:
    """The entries of one split of a dataset (``split``: a name of
    :data:`~perfception.dataset.splits.SPLITS` or ``all``) and the dataset's
    :class:`~perfception.dataset.splits.Splits`."""

    entries: tuple[DatasetEntry, ...]
    splits: Splits
    split: str


def select_split(
    dataset: Path, split: str = ALL, split_file=None, scannet=None, cache=None, seed: int = 0
) -> SplitSelection:
    """The scenes of ``split`` (see :mod:`perfception.dataset.splits` for
    where the splits come from); an empty split is refused, saying why."""
    entries = discover(dataset, scannet, cache)
    names = [e.name for e in entries]
    splits = resolve_splits(
        names,
        [e.split for e in entries],
        Path(split_file) if split_file else None,
        Path(scannet) if scannet else None,
        seed,
        Path(dataset) / "dataset.json",
    )
    chosen = tuple(entries[i] for i in splits.pick(names, split))
    if not chosen:
        raise InputError(
            Path(dataset),
            f"has no scene in the {split} split ({len(entries)} scene(s); the splits are {splits.source})",
            "choose another --split, give a --split-file, or pass --split all (a dataset too small to split)",
        )
    return SplitSelection(chosen, splits, split)


def labelled_entries(entries: Sequence[DatasetEntry]) -> list[DatasetEntry]:
    """Of a dataset index's scenes, those with voxel labels, when some have
    them (a builder's object scenes sit beside its rooms); a released scene
    not converted yet counts as labelled (its labels come with it)."""
    entries = list(entries)
    if not any(e.scene is not None for e in entries):
        return entries

    def labelled(e: DatasetEntry) -> bool:
        if e.scene is None:
            return True
        if e.scene.prepare is not None and not e.scene.path.is_file():
            return True
        return e.scene.labels_file is not None

    return [e for e in entries if labelled(e)] or entries  # none labelled: each is reported by name


def read_entry(
    entry: DatasetEntry,
    voxel_size: float = 0.05,
    class_names: Sequence[str] = SCANNET20_NAMES,
    need_labels: bool = True,
    min_density: float = 0.0,
) -> VoxelScene:
    """One entry's scene as a :class:`VoxelScene`, checked (labels, voxels)."""
    p = entry.location()
    s = (
        scene_from_fit(p, min_density=min_density)
        if entry.kind == "fit"
        else scene_from_cloud(p, voxel_size, class_names)
    )
    if need_labels and s.labels is None:
        raise InputError(p, "has no voxel labels", "run apps/segment.py label SCENE_FILE LABELLED_PLY first")
    if len(s) == 0:
        raise InputError(p, "is an empty scene (no voxels)", "refit it or remove it from the dataset")
    if need_labels and not np.any(s.labels != IGNORE_LABEL):
        raise InputError(
            p,
            "has no labelled voxel (every label is ignored)",
            "check the label transfer (segment.py label prints the share labelled)",
        )
    return replace(s, name=entry.name)


def load_entries(
    entries: Sequence[DatasetEntry],
    voxel_size: float = 0.05,
    class_names: Sequence[str] = SCANNET20_NAMES,
    need_labels: bool = True,
    min_density: float = 0.0,
) -> list:
    """The entries' scenes as :class:`VoxelScene`, all read now (see
    :func:`read_entry`; with ``need_labels`` only :func:`labelled_entries`)."""
    chosen = labelled_entries(entries) if need_labels else list(entries)
    return [read_entry(e, voxel_size, class_names, need_labels, min_density) for e in chosen]


def lazy_entries(
    entries: Sequence[DatasetEntry],
    budget_bytes: int,
    voxel_size: float = 0.05,
    class_names: Sequence[str] = SCANNET20_NAMES,
    min_density: float = 0.0,
):
    """The labelled entries' scenes as a :class:`~..loading.SceneCache`: each
    read (and checked) when a batch first needs it, kept within ``budget_bytes``."""
    from functools import partial

    from ..loading import SceneCache

    read = partial(read_entry, voxel_size=voxel_size, class_names=class_names, min_density=min_density)
    return SceneCache(labelled_entries(entries), read, budget_bytes)


def load_dataset(
    dataset: Path,
    voxel_size: float = 0.05,
    class_names: Sequence[str] = SCANNET20_NAMES,
    need_labels: bool = True,
    min_density: float = 0.0,
    scannet=None,
    cache=None,
) -> list:
    """Every scene of a dataset folder, whatever its split, as
    :class:`VoxelScene` (``scannet`` and ``cache`` as :func:`discover` takes them)."""
    return load_entries(discover(dataset, scannet, cache), voxel_size, class_names, need_labels, min_density)
