"""The dataset index (``dataset.json``) and the one loader every app reads a
dataset through: :func:`open_dataset`.

A dataset is a builder's folder (``dataset.json``, scenes under
``scenes/<id>/``), a released PeRFception dataset (``plenoxel_co3d_*`` /
``plenoxel_scannet_*`` scene folders, see :mod:`.release`), or a plain folder
of fitted scenes: sub-folders holding a ``scene.npz`` (or loose ``*.npz``
scene files), with the classes, where there are any, in a ``labels.csv`` of
``scene,label`` rows.
"""

from __future__ import annotations

import csv
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from ..errors import InputError
from ..io import read_json, read_text, write_json_atomic
from ..run.output import require_complete
from .layout import DatasetLayout
from .manifest import SceneEntry, id_problem
from .status import StatusLog

INDEX_VERSION = 1


@dataclass(frozen=True)
class DatasetScene:
    """One fitted scene of a dataset.

    Attributes:
        id: its name.
        path: the ``scene.npz`` (read it as :attr:`scene_file`).
        label: its class, or None.
        split: train, val or test, or None.
        kind: scannet, rgbd, co3d, nerf (builder datasets), or None.
        metrics: the build's figures (PSNR, SSIM, frames, ...).
        source: the capture it was fitted from (builder datasets), or the
            released scene folder it is converted from, or None.
    """

    id: str
    path: Path
    label: str | None = None
    split: str | None = None
    kind: str | None = None
    metrics: dict = field(default_factory=dict)
    source: Path | None = None
    #: makes ``path`` when it is missing (a released scene's conversion into the cache)
    prepare: Callable[[], object] | None = field(default=None, compare=False, repr=False)

    @property
    def scene_file(self) -> Path:
        """The ``scene.npz`` (a released scene is converted the first time this is read)."""
        if self.prepare is not None and not self.path.is_file():
            self.prepare()
        return self.path

    @property
    def folder(self) -> Path:
        return self.scene_file.parent

    @property
    def labels_file(self) -> Path | None:
        """The voxel labels (``labels.npz`` beside the scene file), if any."""
        p = self.folder / "labels.npz"
        return p if p.is_file() and self.scene_file.name == "scene.npz" else None

    @property
    def poses_folder(self) -> Path | None:
        """The random-pose renders (object scenes of a builder dataset), if any."""
        p = self.folder / "poses"
        return p if p.is_dir() else None


@dataclass(frozen=True)
class Dataset:
    """The scenes of a dataset folder and their classes."""

    root: Path
    scenes: tuple[DatasetScene, ...]
    class_names: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scenes)

    def split(self, name: str) -> list[DatasetScene]:
        return [s for s in self.scenes if s.split == name]

    def label_index(self, scene: DatasetScene) -> int:
        """The class number of a scene (its place in :attr:`class_names`)."""
        if scene.label is None:
            raise InputError(scene.scene_file, "the scene has no label", "give it one in the manifest or labels.csv")
        return self.class_names.index(scene.label)


def open_dataset(path, labels_csv=None, scannet=None, cache=None) -> Dataset:
    """The :class:`Dataset` in ``path`` (see the module docstring);
    ``labels_csv`` names the ``scene,label`` file of a plain folder when it
    is not ``labels.csv`` inside it. A released PeRFception dataset
    (:mod:`.release`) is opened too: its scenes converted into ``cache``
    when first read, ScanNet's labelled from the meshes under ``scannet``."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, "the dataset folder does not exist", "pass a folder built by apps/build_dataset.py")
    layout = DatasetLayout(root)
    if layout.index.is_file():
        require_complete(root, "dataset")
        return _builder_dataset(layout)
    from .release import release_folders

    folders = release_folders(root)
    if folders:
        return _release_dataset(root, folders, Path(scannet) if scannet else None, cache)
    return _plain_dataset(root, Path(labels_csv) if labels_csv else root / "labels.csv")


def _release_dataset(root: Path, folders: list, scannet: Path | None, cache) -> Dataset:
    from .release import (
        PREFIXES,
        cache_folder,
        co3d_categories,
        convert_release_scene,
        folder_kind,
        folder_scene_id,
        release_class,
        scannet_mesh,
    )

    if scannet is not None and not scannet.is_dir():
        raise InputError(
            scannet,
            "the ScanNet folder does not exist",
            "pass the folder holding scans/<scene>/<scene>_vh_clean_2.labels.ply",
        )
    base = cache_folder(root, Path(cache) if cache else None)
    ids = [folder_scene_id(f.name) for f in folders]
    seen: dict = {}
    for f, i in zip(folders, ids, strict=True):
        if (problem := id_problem(i)) is not None:
            raise InputError(f, problem, f"rename the folder to {' / '.join(PREFIXES)}<id> with a plain id")
        if i in seen:
            raise InputError(f, f"holds scene {i!r}, as {seen[i]} does", "keep one copy of each scene in the release")
        seen[i] = f
    labels_csv = root / "labels.csv"
    classes = _read_labels_csv(labels_csv, set(ids)) if labels_csv.is_file() else co3d_categories(root, set(ids))
    scenes = []
    for f, i in zip(folders, ids, strict=True):
        kind = folder_kind(f.name)
        mesh = scannet_mesh(scannet, i) if kind == "scannet" and scannet is not None else None
        out = base / i
        prepare = partial(convert_release_scene, f, out, mesh)
        label = classes.get(i) or (
            release_class(f) if kind == "co3d" else None
        )  # the table first, then the scene's own
        scenes.append(DatasetScene(i, out / "scene.npz", label, None, kind, {}, f, prepare))
    names = tuple(sorted({s.label for s in scenes if s.label is not None}))
    return Dataset(root, tuple(scenes), names, {"source": "release", "cache": str(base)})


def _builder_dataset(layout: DatasetLayout) -> Dataset:
    info = read_json(layout.index, "dataset index", "re-run the builder to rewrite it")
    rows = info.get("scenes")
    if not isinstance(rows, list):
        raise InputError(layout.index, "the dataset index has no 'scenes' list", "re-run the builder to rewrite it")
    scenes = []
    for n, r in enumerate(rows if isinstance(rows, list) else [None]):
        if not isinstance(r, dict) or "id" not in r:
            raise InputError(
                layout.index, f"scene {n} of the index is not an object with an id", "re-run the builder to rewrite it"
            )
        if (problem := id_problem(r["id"])) is not None or r.get("path", f"scenes/{r['id']}") != f"scenes/{r['id']}":
            raise InputError(
                layout.index,
                problem or f"scene {r['id']} points at {r['path']!r}, outside its scenes/{r['id']} folder",
                "re-run the builder to rewrite the index (it names only folders under scenes/)",
            )
        f = layout.scene(r["id"]) / "scene.npz"
        if not f.is_file():
            raise InputError(f, "a scene of the index is missing", "re-run the builder on this dataset folder")
        require_complete(f, "scene file")
        src = Path(r["source"]) if r.get("source") else None
        label, split = r.get("label"), r.get("split")
        if not (label is None or isinstance(label, str)) or split not in (None, "train", "val", "test"):
            raise InputError(
                layout.index,
                f"scene {r['id']}: label {label!r} or split {split!r} is not valid",
                "re-run the builder to rewrite the index",
            )
        scenes.append(DatasetScene(r["id"], f, label, split, r.get("kind"), r.get("metrics", {}), src))
    return Dataset(layout.root, tuple(scenes), tuple(info.get("class_names", ())), info)


def _plain_dataset(root: Path, labels_csv: Path) -> Dataset:
    found = []
    for p in sorted(root.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_dir() and (p / "scene.npz").is_file():
            found.append((p.name, p / "scene.npz"))
        elif p.is_file() and p.suffix == ".npz" and "label" not in p.name and "prediction" not in p.name:
            found.append((p.stem, p))
    if not found:
        raise InputError(
            root,
            "holds no fitted scene (no dataset.json, no */scene.npz, no *.npz)",
            "build one with apps/build_dataset.py, or put scene folders there",
        )
    for _, f in found:  # a folder of fits: one a killed run left half-written is said now, not mid-training
        require_complete(f, "scene file")
    labels = _read_labels_csv(labels_csv, {n for n, _ in found}) if labels_csv.is_file() else {}
    scenes = tuple(DatasetScene(n, f, labels.get(n)) for n, f in found)
    names = tuple(sorted({s.label for s in scenes if s.label is not None}))
    return Dataset(root, scenes, names, {"source": "folder"})


def _read_labels_csv(path: Path, names: set) -> dict:
    import io as _io

    out = {}
    text = read_text(path, "scene,label table", "write scene,label then one row per scene")
    with _io.StringIO(text, newline="") as f:
        for n, row in enumerate(csv.DictReader(f), start=2):
            if "scene" not in row or "label" not in row or row["scene"] is None or row["label"] is None:
                raise InputError(path, "needs a header row scene,label", "write scene,label then one row per scene")
            if row["scene"] not in names:
                raise InputError(path, f"line {n}: no scene {row['scene']!r} in the folder", "fix the name or the row")
            out[row["scene"]] = row["label"].strip()
    return out


def write_index(layout: DatasetLayout, entries: Sequence[SceneEntry], build_config: dict) -> dict:
    """``dataset.json`` from the manifest and the status file: the done
    scenes (with their figures), class names, splits, and what is excluded
    (rejected, defective, failed) or still to do."""
    records = StatusLog(layout.status).read()
    latest = {r.id: r for r in records}
    seconds: dict = {}
    for r in records:  # a resumed scene's time is the sum of its attempts
        seconds[r.id] = seconds.get(r.id, 0.0) + r.seconds
    scenes, excluded, pending = [], {}, []
    for e in entries:
        rec = latest.get(e.id)
        if rec is None:
            pending.append(e.id)
        elif rec.state == "done" and (layout.scene(e.id) / "scene.npz").is_file():
            scenes.append(
                {
                    "id": e.id,
                    "path": f"scenes/{e.id}",
                    "kind": e.kind,
                    "label": e.label,
                    "split": e.split,
                    "source": str(e.path),
                    "labels": (layout.scene(e.id) / "labels.npz").is_file(),
                    "random_poses": (layout.scene(e.id) / "poses").is_dir(),
                    "metrics": {**rec.metrics, "seconds": seconds[e.id]},
                }
            )
        else:
            excluded[e.id] = {"state": rec.state, "reason": rec.reason}
    splits: dict = {}
    for s in scenes:
        if s["split"]:
            splits.setdefault(s["split"], []).append(s["id"])
    index = {
        "version": INDEX_VERSION,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "scenes": scenes,
        "class_names": sorted({s["label"] for s in scenes if s["label"] is not None}),
        "splits": splits,
        "excluded": excluded,
        "pending": pending,
        "build": build_config,
        "versions": versions(),
    }
    write_json_atomic(layout.index, index)
    return index


def versions() -> dict:
    """The versions that built a dataset."""
    import numpy

    from .. import __version__

    out = {"perfception": __version__, "python": platform.python_version(), "numpy": numpy.__version__}
    for name in ("torch", "open3d"):
        try:
            out[name] = __import__(name).__version__
        except ImportError:
            out[name] = None
    return out
