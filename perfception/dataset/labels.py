"""Voxel labels for a fitted scene from a labelled cloud (the ``label`` step
of the builder and of ``apps/segment.py label``): the scene file's voxel
centres in world metres, labelled by :func:`perfception.geometry.labels.transfer_labels`
(nearest labelled point within 5 cm), written as ``labels.npz`` beside it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.classes import IGNORE_LABEL, SCANNET20_NAMES
from ..geometry.labels import VoxelLabels, transfer_labels, write_voxel_labels
from ..run.folder import claim_file


@dataclass(frozen=True)
class LabelResult:
    """The labels file written, the scene's voxel count, the labels and the count per class."""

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
    from ..radiance.formats.scene_file import load_scene

    scene_file = Path(scene_file)
    out = claim_file(out if out is not None else scene_file.with_name("labels.npz"), (scene_file, cloud_path))
    grid = load_scene(scene_file).grid
    if grid.num_voxels == 0:
        raise InputError(scene_file, "the scene has no voxels", "refit it")
    centers = grid.normalization.grid_points_to_world(grid.coords.numpy(), grid.resolution)
    vl, cloud = transfer_labels(centers, cloud_path, max_distance, scene_file)
    write_voxel_labels(out, vl.labels, vl.distance, SCANNET20_NAMES, vl.share_labelled, str(cloud))
    counts = np.bincount(vl.labels[vl.labels != IGNORE_LABEL], minlength=len(SCANNET20_NAMES))
    return LabelResult(out, grid.num_voxels, vl, {SCANNET20_NAMES[i]: int(c) for i, c in enumerate(counts) if c})
