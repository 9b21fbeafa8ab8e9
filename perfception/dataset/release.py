"""The released PeRFception datasets, opened as datasets of ours.

A release root holds one folder per scene, as the authors lay them out
(possibly in chunk sub-folders, up to :data:`MAX_DEPTH` levels down):
``plenoxel_co3d_<sequence>`` (``last.ckpt`` + ``config.gin``; PeRFception-CO3D)
and ``plenoxel_scannet_<scene>`` / ``plenoxel_torch_<scene>`` (``data.ckpt`` +
``args.txt`` + ``trans_info.npz``; PeRFception-ScanNet), or the
NeRF-Downstream ``data.npz`` made from them.

Each scene is converted (:mod:`perfception.radiance.formats.foreign`) the first time
something reads its scene file, into a cache folder
(``PERFCEPTION_CACHE``, default ``~/.cache/perfception``, then
``releases/<root name>-<hash>/<id>/``), never into the release itself; a
converted scene is reused while its source is unchanged (same size and
modification time).

Labels: a CO3D scene's class is its category, from the authors'
``co3d_list.json`` (sequence -> category) at the root, or a ``labels.csv``
(``scene,label``, scene = the folder name without its prefix) there; a
ScanNet scene's voxels take the labels of its ScanNet label mesh
(``<scene>_vh_clean_2.labels.ply`` under ``scannet_root``, in
``scans/<scene>/``, ``<scene>/`` or flat), transferred at 5 cm as the
builder does.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..errors import InputError
from ..io import read_json, read_text, write_json_atomic
from ..resources import cache_dir
from ..run.folder import atomic_folder, resolve

#: folder-name prefix -> kind
PREFIXES = {"plenoxel_co3d_": "co3d", "plenoxel_scannet_": "scannet", "plenoxel_torch_": "scannet"}
#: how deep scene folders are looked for under a release root (chunk folders)
MAX_DEPTH = 3
SCENE_FILES = ("last.ckpt", "data.ckpt", "data.npz")
PROGRAM = "convert"


def folder_kind(name: str) -> str | None:
    return next((k for p, k in PREFIXES.items() if name.startswith(p)), None)


def folder_scene_id(name: str) -> str:
    return next(name[len(p) :] for p in PREFIXES if name.startswith(p))


def release_folders(root: Path) -> list[Path]:
    """The scene folders of a release root (sorted), or [] when it is not one."""
    found, todo = [], [(Path(root), 0)]
    while todo:
        folder, depth = todo.pop()
        try:
            entries = sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
        except OSError:
            continue
        for p in entries:
            if folder_kind(p.name) and any((p / n).is_file() for n in SCENE_FILES):
                found.append(p)
            elif depth + 1 < MAX_DEPTH and not folder_kind(p.name):
                todo.append((p, depth + 1))
    return sorted(found, key=lambda p: p.name)


def cache_folder(root: Path, cache: Path | None) -> Path:
    """Where a release's converted scenes go (refused inside the release)."""
    root = resolve(root)
    base = resolve(cache if cache is not None else cache_dir())
    if base == root or root in base.parents:
        raise InputError(
            base,
            "is inside the release it would cache",
            "give a cache folder outside the release (PERFCEPTION_CACHE or cache=)",
        )
    digest = hashlib.sha1(str(root).encode()).hexdigest()[:10]
    return base / "releases" / f"{root.name}-{digest}"


def scannet_mesh(scannet_root: Path, scene: str) -> Path | None:
    """The ScanNet label mesh of ``scene`` under ``scannet_root``, or None."""
    name = f"{scene}_vh_clean_2.labels.ply"
    for p in (
        scannet_root / "scans" / scene / name,
        scannet_root / scene / name,
        scannet_root / name,
        scannet_root / f"{scene}.ply",
    ):
        if p.is_file():
            return p
    return None


def release_class(folder: Path) -> str | None:
    """A CO3D release scene's own class: its ``class_info.txt`` (what the
    authors' ``on_train_start`` wrote beside ``label_info.npz``), else
    ``label_info.npz``'s ``class_label``; None without either."""
    info = folder / "class_info.txt"
    if info.is_file():
        name = read_text(info, "class name", "restore the release's class_info.txt").strip()
        if name:
            return name
    from ..radiance.formats.perfception_release import read_label_info

    label = read_label_info(folder)
    return None if label is None else label["class_label"]


def co3d_categories(root: Path, ids: set) -> dict:
    """Scene id -> category from the authors' ``co3d_list.json`` at the root ({} without one)."""
    p = root / "co3d_list.json"
    if not p.is_file():
        return {}
    table = read_json(p, "table of sequence -> category", "restore the authors' co3d_list.json")
    return {str(k): str(v) for k, v in table.items() if str(k) in ids}


def _stamp(src: Path) -> dict:
    files = sorted(p for p in src.iterdir() if p.is_file()) if src.is_dir() else [src]
    return {p.name: [p.stat().st_size, p.stat().st_mtime_ns] for p in files}


def convert_release_scene(src: Path, out: Path, mesh: Path | None) -> Path:
    """Convert one release scene folder into ``out`` (a scene folder of ours),
    with voxel labels from ``mesh`` when given; reused when ``out`` holds this
    source's conversion already. Returns the scene file."""
    from ..geometry.labels import read_labelled_cloud
    from ..radiance.formats.foreign import read_foreign, write_scene_files
    from .labels import label_scene_file

    stamp = {"source": str(resolve(src)), "files": _stamp(src), "mesh": str(mesh) if mesh else None}
    done = out / "convert.json"
    try:
        if (out / "scene.npz").is_file() and read_json(done, "conversion stamp", "", dict) == stamp:
            return out / "scene.npz"
    except InputError:  # no stamp, or a damaged one: convert again
        pass
    center = None
    if mesh is not None:  # a trans_info without pcd_mean is centred on the mesh (see .radiance.perfception_checkpoint)
        center = read_labelled_cloud(mesh).points.mean(0)
    foreign = read_foreign(src, center)
    with atomic_folder(out, PROGRAM, (src,)) as tmp:
        write_scene_files(foreign, tmp, PROGRAM)
        if mesh is not None:
            label_scene_file(tmp / "scene.npz", mesh)
        write_json_atomic(tmp / "convert.json", stamp)
    return out / "scene.npz"
