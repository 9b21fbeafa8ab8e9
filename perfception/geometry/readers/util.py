"""Small helpers the readers share."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

from ...errors import InputError
from ..scene import FrameLoader, FrameRecord, Scene, SkippedFrame
from .common import intrinsics_problem


def numeric_stem_key(path: Path):
    """Sort key that orders ``2.jpg`` before ``10.jpg`` (numbers inside names compare as numbers)."""
    parts = re.split(r"(\d+)", path.name)
    return [int(p) if p.isdigit() else p for p in parts]


def finish_scene(
    root: Path,
    fmt: str,
    records: list[FrameRecord],
    loader: FrameLoader,
    skipped: list[SkippedFrame],
    metadata: dict,
) -> Scene:
    """Build the scene, or fail clearly if no frame survived or a camera's
    intrinsics are unusable (every reader's cameras pass this one check)."""
    for r in records:
        problem = intrinsics_problem(r.camera)
        if problem is not None:
            raise InputError(r.files.pose or root, f"frame {r.name}: {problem}", "fix the camera intrinsics")
    if not records:
        if skipped:
            why = Counter(s.reason for s in skipped).most_common(3)
            reasons = "; ".join(f"{n} x {r}" for r, n in why)
            raise InputError(
                root,
                f"no usable frame: all {len(skipped)} frames were skipped ({reasons})",
                "check the poses and files of this scene",
            )
        raise InputError(root, "the scene holds no frame", "check that this is the right folder")
    return Scene(Path(root), fmt, records, loader, skipped, metadata)
