"""Scenes on disk: our scene file (uint8 SH, float16 or float32 density,
cameras, background), svox2's grids, PeRFception's release checkpoints
and the other programs' scenes :func:`read_foreign` detects."""

from __future__ import annotations

from ...exports import lazy_exports

#: public name -> the module of this package that defines it
_WHERE = {
    "SceneFile": "scene_file",
    "load_scene": "scene_file",
    "save_scene": "scene_file",
    "ForeignScene": "foreign",
    "read_foreign": "foreign",
    "detect_kind": "foreign",
    "write_scene_folder": "foreign",
    "read_svox2": "svox2",
    "write_svox2": "svox2",
    "read_perfception_checkpoint": "perfception_release",
    "write_perfception_checkpoint": "perfception_release",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _WHERE)
