"""Datasets of fitted scenes: the builder (captures in, a PeRFception
dataset folder out, resumable, on a local process pool or Ray) and the one
loader the apps read a dataset through (:func:`open_dataset`).

Importing the package is cheap (no torch, Open3D or Ray): each name below
is imported from its module on first use.
"""

from __future__ import annotations

from ..exports import lazy_exports

#: public name -> the module of this package that defines it
_WHERE = {
    "BuildConfig": "job",
    "BuildSummary": "builder",
    "Dataset": "index",
    "DatasetLayout": "layout",
    "DatasetScene": "index",
    "EngineConfig": "engine",
    "KINDS": "manifest",
    "SceneEntry": "manifest",
    "SceneOutcome": "job",
    "StatusLog": "status",
    "StatusRecord": "status",
    "build_dataset": "builder",
    "build_scene": "job",
    "discover_co3d": "manifest",
    "discover_folders": "manifest",
    "discover_scannet": "manifest",
    "label_scene_file": "labels",
    "load_entries": "builder",
    "open_dataset": "index",
    "prepare_renders": "renders",
    "read_manifest": "manifest",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _WHERE)
