"""Semantic labels onto voxels: nearest labelled point within a distance.

Input clouds are ScanNet's ``*_vh_clean_2.labels.ply`` (vertex ``label`` =
NYU40 id; read with :mod:`.ply`, which keeps the ``ushort`` property that
Open3D's reader drops), or an ``.npz`` with ``points`` (N, 3) metres,
``labels`` (N,) and optionally ``colors`` (N, 3) uint8 and ``class_names``
(a class table: label ``i`` is ``class_names[i]``).

Each voxel centre (world coordinates) takes the label of its nearest
labelled point (Open3D's KD-tree search) if that point is within
``max_distance`` (5 cm, as PeRFception), else :data:`IGNORE_LABEL`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from ..errors import InputError
from ..io import read_npz, savez_atomic
from .classes import IGNORE_LABEL, SCANNET20_NAMES, nyu40_to_scannet20
from .ply import read_ply

#: the voxel-labels file (``labels.npz`` beside a scene file)
LABELS_FORMAT = "perfception-voxel-labels"

#: Label spaces a cloud can be in.
NYU40 = "nyu40"
TRAIN = "train"  # already 0..C-1 train labels (with a class table)


@dataclass(frozen=True)
class LabelledCloud:
    """Points (N, 3) float64 in metres with integer labels (N,), in ``label_space``.

    ``class_names`` is the class table when the file gives one (``train``
    labels index it), else None (NYU40 ids).
    """

    points: np.ndarray
    labels: np.ndarray
    colors: np.ndarray | None
    label_space: str
    class_names: tuple | None
    path: Path | None = None


def read_labelled_cloud(path) -> LabelledCloud:
    """A labelled ``.ply`` (NYU40 ids) or ``.npz`` (see the module docstring)."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        d = read_ply(path)
        if d.labels is None:
            raise InputError(
                path,
                "the PLY has no per-vertex 'label' property",
                "pass a ScanNet *_vh_clean_2.labels.ply or a cloud with labels",
            )
        return LabelledCloud(d.points, d.labels.astype(np.int64), d.colors, NYU40, None, path)
    if path.suffix.lower() == ".npz":
        if not path.is_file():
            raise InputError(path, "the labelled cloud is missing", "check the path")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as e:
            raise InputError(
                path, f"cannot be read as .npz ({type(e).__name__})", "write it with numpy.savez"
            ) from None
        if "points" not in data or "labels" not in data:
            raise InputError(
                path,
                "needs 'points' (N, 3) and 'labels' (N,) arrays",
                "save them with numpy.savez(points=..., labels=...)",
            )
        pts = np.asarray(data["points"], dtype=np.float64)
        lab = np.asarray(data["labels"]).astype(np.int64)
        if pts.ndim != 2 or pts.shape[1] != 3 or lab.shape != (len(pts),):
            raise InputError(
                path, f"points are {pts.shape} and labels {lab.shape}", "points must be (N, 3) and labels (N,)"
            )
        names = tuple(str(n) for n in data["class_names"]) if "class_names" in data else None
        colors = np.asarray(data["colors"], dtype=np.uint8) if "colors" in data else None
        space = TRAIN if names is not None else NYU40
        if names is not None:
            bad = lab[(lab != IGNORE_LABEL) & ((lab < 0) | (lab >= len(names)))]
            if len(bad):
                raise InputError(
                    path,
                    f"label {int(bad[0])} is outside its class table of {len(names)} classes",
                    "labels must index class_names (or be the ignore label 255)",
                )
        return LabelledCloud(pts, lab, colors, space, names, path)
    raise InputError(
        path, "is not a .ply or .npz labelled cloud", "pass *_vh_clean_2.labels.ply or an .npz with points and labels"
    )


def train_labels(cloud: LabelledCloud, class_names: Sequence[str] = SCANNET20_NAMES) -> np.ndarray:
    """The cloud's labels as train labels 0..C-1 of ``class_names`` (255 ignored).

    NYU40 clouds map through the ScanNet-20 table; clouds with their own class
    table must use the same classes in the same order.
    """
    if cloud.label_space == NYU40:
        if tuple(class_names) != tuple(SCANNET20_NAMES):
            raise InputError(
                cloud.path,
                "NYU40-labelled clouds map to the ScanNet-20 classes only",
                "give the cloud a class table, or train on ScanNet-20",
            )
        return nyu40_to_scannet20(cloud.labels)
    if tuple(cloud.class_names) != tuple(class_names):
        raise InputError(
            cloud.path,
            f"its class table ({', '.join(cloud.class_names[:4])}...) differs from the one in use "
            f"({', '.join(list(class_names)[:4])}...)",
            "relabel the cloud to the same classes in the same order",
        )
    return cloud.labels.copy()


@dataclass(frozen=True)
class VoxelLabels:
    """Per-voxel labels (M,) int64 (255 ignored), the distance to the nearest
    labelled point (M,) in metres, and the share of voxels labelled."""

    labels: np.ndarray
    distance: np.ndarray
    share_labelled: float


def nearest_labels(
    centers: np.ndarray, cloud_points: np.ndarray, cloud_labels: np.ndarray, max_distance: float = 0.05
) -> VoxelLabels:
    """Nearest labelled point per voxel centre with Open3D's KD-tree (see module)."""
    if len(centers) == 0:
        return VoxelLabels(np.zeros(0, np.int64), np.zeros(0), 0.0)
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(cloud_points, dtype=np.float64)))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(centers, dtype=np.float64)), 1)
    idx = idx.numpy()[:, 0].astype(np.int64)
    dist = np.sqrt(np.maximum(d2.numpy()[:, 0], 0.0))
    lab = np.where(dist <= max_distance, cloud_labels[idx], IGNORE_LABEL).astype(np.int64)
    share = float(np.mean(lab != IGNORE_LABEL)) if len(lab) else 0.0
    return VoxelLabels(lab, dist, share)


def check_overlap(centers: np.ndarray, points: np.ndarray, where: Path | None, scene: Path | None = None) -> None:
    """Refuse a cloud whose bounding box misses the scene's (another frame or unit)."""
    if len(points) == 0:
        raise InputError(where, "the labelled cloud has no points", "pass a non-empty cloud")
    lo_c, hi_c = centers.min(0), centers.max(0)
    lo_p, hi_p = points.min(0), points.max(0)
    if np.any(hi_c < lo_p) or np.any(hi_p < lo_c):
        raise InputError(
            where,
            f"the labelled cloud (box {np.round(lo_p, 2).tolist()}..{np.round(hi_p, 2).tolist()}) does not overlap "
            "the scene"
            f"{' ' + str(scene) if scene else ''} (box {np.round(lo_c, 2).tolist()}..{np.round(hi_c, 2).tolist()})",
            "the cloud and the scene must be in the same world frame and units (metres)",
        )


def check_coverage(labels: VoxelLabels, where: Path | None, min_share: float = 0.05) -> None:
    """Refuse a transfer that reached almost no voxel (boxes overlap, surfaces do not)."""
    share = labels.share_labelled
    if share < min_share:
        raise InputError(
            where,
            f"only {share * 100:.1f}% of the scene's voxels lie within reach of a labelled point",
            "check that the cloud is in the scene's world frame (and metres), or raise ${max_distance}",
        )


def write_voxel_labels(
    path: Path, labels: np.ndarray, distance: np.ndarray, class_names: Sequence[str], share: float, source: str
) -> None:
    """The voxel-labels file: ``labels`` (one per voxel of a scene file, in
    its row order; 255 ignored), ``distance`` to the nearest labelled point
    (m), the class table, the share labelled and the cloud it came from."""
    savez_atomic(
        path,
        format=np.array(LABELS_FORMAT),
        labels=labels.astype(np.uint8 if labels.max(initial=0) <= 255 else np.int64),
        distance=distance.astype(np.float32),
        class_names=np.array(list(class_names)),
        share_labelled=np.array(share),
        source=np.array(source),
    )


def read_voxel_labels(path: Path, n: int) -> np.ndarray:
    """The (n,) int64 labels of a voxel-labels file for a scene of ``n`` voxels."""
    fix = "write it again with apps/segment.py label"
    lab = read_npz(path, "perfception voxel-label file", fix, required=("format", "labels"))
    if str(lab["format"]) != LABELS_FORMAT:
        raise InputError(path, "is not a perfception voxel-label file", fix)
    labels = lab["labels"].astype(np.int64)
    if labels.shape != (n,):
        raise InputError(
            path,
            f"holds {len(labels)} labels for a scene of {n} voxels",
            "label this scene file again (it was refitted)",
        )
    classes = len(lab["class_names"]) if "class_names" in lab and lab["class_names"].ndim == 1 else 256
    bad = (labels != IGNORE_LABEL) & ((labels < 0) | (labels >= classes))
    if bad.any():
        raise InputError(
            path,
            f"holds label {int(labels[bad][0])}, outside its {classes} classes (0-{classes - 1}, or {IGNORE_LABEL} "
            "for none)",
            fix,
        )
    return labels


def transfer_labels(
    centers: np.ndarray, cloud_path, max_distance: float = 0.05, scene: Path | None = None
) -> tuple[VoxelLabels, Path]:
    """Labels for voxel centres (N, 3) world metres from a labelled cloud:
    its train labels (:func:`train_labels`), the nearest labelled point within
    ``max_distance`` (:func:`nearest_labels`), after checking that the cloud
    overlaps the voxels and reaches enough of them. Returns the labels and the
    cloud's path."""
    cloud = read_labelled_cloud(cloud_path)
    check_overlap(centers, cloud.points, cloud.path, scene)
    vl = nearest_labels(centers, cloud.points, train_labels(cloud), max_distance)
    check_coverage(vl, cloud.path)
    return vl, cloud.path
