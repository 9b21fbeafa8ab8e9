"""Datasets of fitted scenes: the builder (captures in, a PeRFception
dataset folder out, resumable, on a local process pool or Ray) and the one
loader the apps read a dataset through (:func:`open_dataset`)."""

from .builder import BuildSummary, build_dataset, load_entries
from .engine import EngineConfig
from .index import Dataset, DatasetScene, open_dataset
from .job import BuildConfig, SceneOutcome, build_scene
from .layout import DatasetLayout
from .manifest import KINDS, SceneEntry, discover_co3d, discover_folders, discover_scannet, read_manifest
from .status import StatusLog, StatusRecord

__all__ = [
    "BuildConfig",
    "BuildSummary",
    "Dataset",
    "DatasetLayout",
    "DatasetScene",
    "EngineConfig",
    "KINDS",
    "SceneEntry",
    "SceneOutcome",
    "StatusLog",
    "StatusRecord",
    "build_dataset",
    "build_scene",
    "discover_co3d",
    "discover_folders",
    "discover_scannet",
    "load_entries",
    "open_dataset",
    "read_manifest",
]
