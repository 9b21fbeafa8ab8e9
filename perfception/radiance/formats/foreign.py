"""Scenes other programs wrote, opened as ours: what ``apps/convert.py``
reads, and the folder of ours it writes.

Three kinds are recognised (:func:`detect_kind`):

``svox2``
    a grid saved by svox2's ``SparseGrid.save`` (:mod:`.svox2_grid`);
``perfception-ckpt``
    a PeRFception release scene folder or its Lightning checkpoint
    (:mod:`.perfception_checkpoint`);
``downstream-npz``
    the ``data.npz`` the authors' NeRF-Downstream scripts make from those
    checkpoints (``links``, ``density``, ``sh`` uint8 with ``sh_min`` /
    ``sh_scale``, ``reso``; ScanNet's also ``labels`` (NYU40 ids) and
    ``dists``). CO3D's is the 128^3 stride-2 variant: the 256^3 voxels whose
    three coordinates are even, indexed at 128^3 (``reso`` is then
    ``[[128]*3, [256]*3]``, the data's resolution first); each kept voxel
    sits a quarter of a 128^3 voxel from the centre it is given here, which
    is the variant's own approximation. It holds no frame: the scene is the
    releases' normalised cube (center 0, radius 1), and no background.

A converted scene is one folder (:func:`write_scene_folder`): ``scene.npz``,
``labels.npz`` where the source carried voxel labels, ``init_grid.npz`` where
it carried the voxels its fit started from, and ``source.json`` naming what
it came from. Loading never runs pickled code (see
:func:`perfception.run.state.load_foreign_state`).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...geometry.classes import IGNORE_LABEL, SCANNET20_NAMES, nyu40_to_scannet20
from ...geometry.labels import write_voxel_labels
from ...geometry.normalization import Normalization
from ...geometry.occupancy import OccupancyGrid
from ...io import read_npz, write_json_atomic
from ...run.folder import atomic_folder, stamp
from .perfception_release import CHECKPOINTS, init_grid_from_release, read_perfception_checkpoint
from .scene_file import FORMAT, SceneFile, save_scene
from .svox2 import Svox2Arrays, read_svox2, scene_from_svox2

KINDS = ("svox2", "perfception-ckpt", "downstream-npz")
DOWNSTREAM_FIX = "pass a data.npz written by NeRF-Downstream's preprocess scripts (links, density, sh, reso)"
#: what a label farther than this from its point (``dists``, metres) becomes: ignored
LABEL_DISTANCE_M = 0.05


@dataclass
class ForeignScene:
    """A scene read from another program's files.

    Attributes:
        scene: the scene (world frame: the source's, see each reader).
        kind: one of :data:`KINDS`.
        source: the file or folder it was read from.
        init_grid: the voxels the source's fit started from, or None.
        labels: (N,) int64 ScanNet-20 train labels per voxel of ``scene``
            (its row order; 255 ignored), or None.
        label_distance: (N,) metres from each voxel to its labelled point, or None.
    """

    scene: SceneFile
    kind: str
    source: Path
    init_grid: OccupancyGrid | None = None
    labels: np.ndarray | None = None
    label_distance: np.ndarray | None = None


def _npz_keys(path: Path) -> set:
    try:
        with zipfile.ZipFile(path) as z:
            return {n[:-4] for n in z.namelist() if n.endswith(".npy")}
    except (zipfile.BadZipFile, OSError):
        return set()


def detect_kind(path) -> str:
    """Which of :data:`KINDS` ``path`` is, or an :class:`InputError` saying what it is not."""
    path = Path(path)
    if path.is_dir():
        if any((path / n).is_file() for n in CHECKPOINTS):
            return "perfception-ckpt"
        if (path / "data.npz").is_file():
            return "downstream-npz"
        raise InputError(path, f"is a folder with no {' / '.join(CHECKPOINTS)} and no data.npz", _FIX_ANY)
    if not path.is_file():
        raise InputError(path, "does not exist", _FIX_ANY)
    if path.suffix == ".ckpt":
        return "perfception-ckpt"
    keys = _npz_keys(path)
    if "format" in keys and path.suffix == ".npz":
        fmt = str(np.load(path, allow_pickle=False)["format"])
        if fmt == FORMAT:
            raise InputError(
                path,
                "is already a perfception scene file",
                "use it as it is, or pass --to svox2 / perfception-ckpt to write it out",
            )
    if {"links", "density_data", "sh_data"} <= keys:
        return "svox2"
    if {"links", "density", "sh", "reso"} <= keys:
        return "downstream-npz"
    if keys:
        raise InputError(
            path, f"is an .npz of none of the known layouts (it holds {', '.join(sorted(keys)[:6])})", _FIX_ANY
        )
    raise InputError(path, "is neither an .npz grid nor a Lightning checkpoint", _FIX_ANY)


_FIX_ANY = (
    "pass a svox2 grid (.npz from SparseGrid.save), a PeRFception release scene folder "
    "(last.ckpt or data.ckpt) or a NeRF-Downstream data.npz"
)


def read_foreign(path, scan_center=None) -> ForeignScene:
    """The scene in ``path`` (any of :data:`KINDS`); ``scan_center`` is the
    ScanNet label mesh's centroid for a release whose ``trans_info`` has no
    ``pcd_mean`` (see :mod:`.perfception_checkpoint`)."""
    path = Path(path)
    kind = detect_kind(path)
    if kind == "svox2":
        return ForeignScene(read_svox2(path), kind, path)
    if kind == "perfception-ckpt":
        scene = read_perfception_checkpoint(path, scan_center)
        folder = path if path.is_dir() else path.parent
        return ForeignScene(scene, kind, path, init_grid_from_release(folder, scene))
    return read_downstream_npz(path / "data.npz" if path.is_dir() else path)


def read_downstream_npz(path) -> ForeignScene:
    """A NeRF-Downstream ``data.npz`` (see the module docstring)."""
    path = Path(path)
    d = read_npz(path, "NeRF-Downstream data.npz", DOWNSTREAM_FIX, required=("links", "density", "sh", "reso"))
    reso = np.asarray(d["reso"]).reshape(-1, 3)
    r = int(reso[0, 0])
    if not np.all(reso[0] == r) or r < 2:
        raise InputError(path, f"its reso {reso.tolist()} is not a cube", DOWNSTREAM_FIX)
    links = np.asarray(d["links"]).astype(np.int64).reshape(-1)
    n = len(links)
    sh = np.asarray(d["sh"])
    if sh.dtype == np.uint8:
        if "sh_min" not in d or "sh_scale" not in d:
            raise InputError(path, "holds uint8 SH without sh_min and sh_scale", DOWNSTREAM_FIX)
        sh = sh.astype(np.float32) * d["sh_scale"].astype(np.float32).reshape(1, -1) + d["sh_min"].astype(
            np.float32
        ).reshape(1, -1)
    density = np.asarray(d["density"], np.float32).reshape(n, -1) if d["density"].size == n else None
    if density is None or sh.shape[0] != n:
        raise InputError(path, f"holds {d['density'].shape} densities and {sh.shape} SH for {n} links", DOWNSTREAM_FIX)
    arrays = Svox2Arrays(r, links, density[:, 0], sh.astype(np.float32), Normalization(np.zeros(3), 1.0))
    scene = scene_from_svox2(arrays, path, DOWNSTREAM_FIX, {"source": "nerf-downstream", "file": str(path)})
    out = ForeignScene(scene, "downstream-npz", path)
    if "labels" in d:
        labels = np.asarray(d["labels"]).astype(np.int64).reshape(-1)
        if labels.shape != (n,):
            raise InputError(path, f"holds {len(labels)} labels for {n} voxels", DOWNSTREAM_FIX)
        dist = np.asarray(d["dists"], np.float32).reshape(-1) if "dists" in d else np.zeros(n, np.float32)
        order = np.argsort(links, kind="stable")  # the scene's rows are in voxel order
        lab = nyu40_to_scannet20(np.where(labels < 0, 0, labels))[order]
        dist = dist[order]
        lab[(labels[order] < 0) | (dist > LABEL_DISTANCE_M)] = IGNORE_LABEL
        out.labels, out.label_distance = lab, dist
    return out


def write_scene_folder(foreign: ForeignScene, out, program: str = "convert", inputs=()) -> Path:
    """Write ``foreign`` as one scene folder of ours (see the module
    docstring), whole or not at all; returns the scene file's path."""
    with atomic_folder(out, program, (foreign.source, *inputs)) as tmp:
        write_scene_files(foreign, tmp, program)
    return Path(out) / "scene.npz"


def write_scene_files(foreign: ForeignScene, folder: Path, program: str = "convert") -> None:
    """The files of a converted scene folder, into ``folder`` (already ours)."""
    save_scene(folder / "scene.npz", foreign.scene)
    if foreign.init_grid is not None:
        foreign.init_grid.save(folder / "init_grid.npz")
    if foreign.labels is not None:
        lab = foreign.labels
        share = float(np.mean(lab != IGNORE_LABEL)) if len(lab) else 0.0
        write_voxel_labels(
            folder / "labels.npz", lab, foreign.label_distance, SCANNET20_NAMES, share, str(foreign.source)
        )
    g = foreign.scene.grid
    source = {
        "kind": foreign.kind,
        "source": str(Path(foreign.source).resolve()),
        "resolution": g.resolution,
        "voxels": g.num_voxels,
        "background": foreign.scene.background.get("type"),
        "world_to_unit": g.normalization.world_to_unit.tolist(),
        "labels": foreign.labels is not None,
    }
    write_json_atomic(folder / "source.json", stamp(source, program))


def scene_tensor_summary(scene: SceneFile) -> str:
    """One line: resolution, voxels, density range, background."""
    g = scene.grid
    d = g.density.detach()
    hi = float(d.max()) if len(d) else 0.0
    bg = scene.background.get("type", "constant")
    return f"{g.resolution}^3 grid, {g.num_voxels:,} voxels (density up to {hi:.3g}), background {bg}"
