"""Voxel labels for a fitted scene from a labelled cloud (the ``label`` step)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...geometry.classes import IGNORE_LABEL, SCANNET20_NAMES
from ...geometry.labels import (
    VoxelLabels,
    check_coverage,
    check_overlap,
    nearest_labels,
    read_labelled_cloud,
    train_labels,
)
from ...run.folder import claim_file
from .data import scene_from_fit, write_voxel_labels


@dataclass(frozen=True)
class LabelResult:
    path: Path
    voxels: int
    labels: VoxelLabels
    counts: dict


def label_scene_file(scene_file, cloud_path, max_distance: float = 0.05, out: Path | None = None) -> LabelResult:
    """Label every voxel of ``scene_file`` (its centre in world coordinates)
    with the nearest point of the labelled cloud within ``max_distance`` m;
    writes ``labels.npz`` beside the scene file unless ``out`` is given.

    Raises :class:`InputError` for an empty scene, a cloud in another frame
    (no overlap) or one that reaches under 5 % of the voxels.
    """
    scene_file = Path(scene_file)
    scene = scene_from_fit(scene_file, load_labels=False)
    if len(scene) == 0:
        raise InputError(scene_file, "the scene has no voxels", "refit it")
    cloud = read_labelled_cloud(cloud_path)
    check_overlap(scene.centers, cloud.points, cloud.path, scene_file)
    vl = nearest_labels(scene.centers, cloud.points, train_labels(cloud), max_distance)
    check_coverage(vl, cloud.path)
    out = claim_file(out if out is not None else scene_file.with_name("labels.npz"), (scene_file, cloud_path))
    write_voxel_labels(out, vl.labels, vl.distance, SCANNET20_NAMES, vl.share_labelled, str(cloud.path))
    counts = np.bincount(vl.labels[vl.labels != IGNORE_LABEL], minlength=len(SCANNET20_NAMES))
    return LabelResult(out, len(scene), vl, {SCANNET20_NAMES[i]: int(c) for i, c in enumerate(counts) if c})
