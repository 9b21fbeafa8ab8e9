"""The PeRFception releases' Plenoxel checkpoints (PeRFception-CO3D and
-ScanNet), read into our scenes and written from them.

A release scene folder (``plenoxel_co3d_<sequence>``, ``plenoxel_scannet_<scene>``
or ``plenoxel_torch_<scene>``) holds a PyTorch Lightning checkpoint,
``last.ckpt`` (CO3D) or ``data.ckpt`` (ScanNet), in the layout of the
authors' ``LitPlenoxel.on_save_checkpoint``:

========================================= ============================================================
key                                       meaning
========================================= ============================================================
``reso_idx``                              which of the config's resolutions the grid is at
``state_dict["model.links_idx"]``         (N,) voxels as ``x R1 R2 + y R2 + z`` at that resolution;
                                          data row ``k`` is voxel ``links_idx[k]``
``state_dict["model.density_data"]``      (N, 1) density per unit of the normalised cube (or uint8,
                                          with ``model.density_data_min`` / ``_scale`` at the top level)
``state_dict["model.sh_data"]``           (N, 27) SH, R/G/B blocks; uint8 with top-level
                                          ``model.sh_data_min`` / ``model.sh_data_scale`` (1, 27)
                                          when quantised (``q = round((x - min) / scale)``)
``state_dict["model.background_data"]``   (M, L, 4) the MSI (colour coefficient, density), quantised
                                          like the SH (top-level ``model.background_data_min`` /
                                          ``_scale``); ``model.background_links`` (2 H, H)
========================================= ============================================================

Beside it: ``config.gin`` (``LitPlenoxel.reso``, ``background_brightness``)
or ``args.txt`` (``reso = [[...]]``); for ScanNet ``trans_info.npz`` or
``trans.npz`` (``T``, ``pcd_mean``, ``scene_scale``: the scan is normalised
into the cube as ``unit = scene_scale T[:3, :3] (x - pcd_mean)``, so our scene
keeps the scan's own world frame and its ScanNet label mesh transfers onto
the voxels); ``init.npy`` / ``thick.npy`` (the point-cloud voxels the
ScanNet fit started from, kept as our ``init_grid.npz``). The releases train
in a normalised frame whose cube has center 0 and radius 1; without a
``trans_info`` that frame is the scene's world. The grid renders as svox2
renders it, so it converts through :mod:`.svox2_grid`.

The authors' code is the specification (POSTECH-CVLab/PeRFception,
``model/plenoxel_torch/model.py``); nothing of it is run or imported: the
checkpoint is read with ``weights_only=True`` (Lightning's ``AttributeDict``
read as a dict). A checkpoint this module writes also holds top-level
``perfception_*`` keys (the world-to-cube map, our background model and the
cameras as we hold them), which the authors' code ignores and which make
our scene -> checkpoint -> our scene exact up to the SH quantisation.
"""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import torch

from ...errors import InputError
from ...geometry.camera import Camera
from ...geometry.normalization import Normalization
from ...geometry.occupancy import OccupancyGrid
from ...geometry.voxel_index import grid_coords, linear_index
from ...io import read_npz, savez_atomic, write_text_atomic
from ...run.state import load_foreign_state, save_foreign_state
from .scene_file import (
    SceneFile,
    background_arrays,
    background_from_arrays,
    camera_arrays,
    cameras_from_arrays,
)
from .svox2 import Svox2Arrays, scene_from_svox2, svox2_from_scene

#: checkpoint file names, in the order they are looked for
CHECKPOINTS = ("last.ckpt", "data.ckpt")
TRANS_FILES = ("trans_info.npz", "trans.npz")
FIX = "pass a PeRFception release scene folder (last.ckpt or data.ckpt with its config.gin or args.txt)"
#: the Lightning version the releases were written with (Lightning's migrations leave this layout alone)
LIGHTNING_VERSION = "1.5.5"


def find_checkpoint(src: Path) -> Path:
    """The checkpoint of a release scene folder (or the file itself)."""
    src = Path(src)
    if src.is_file():
        return src
    for name in CHECKPOINTS:
        if (src / name).is_file():
            return src / name
    raise InputError(src, f"holds no PeRFception checkpoint ({' or '.join(CHECKPOINTS)})", FIX)


def read_config(folder: Path) -> dict:
    """``LitPlenoxel.*`` of ``config.gin`` or the ``key = value`` lines of
    ``args.txt`` (values as Python literals where they parse)."""
    for name, pattern in (
        ("config.gin", r"^\s*LitPlenoxel\.(\w+)\s*=\s*(.+?)\s*$"),
        ("args.txt", r"^\s*(\w+)\s*=\s*(.+?)\s*$"),
    ):
        p = folder / name
        if p.is_file():
            out = {}
            for line in p.read_text(errors="replace").splitlines():
                m = re.match(pattern, line)
                if m:
                    try:
                        out[m.group(1)] = ast.literal_eval(m.group(2))
                    except (ValueError, SyntaxError):
                        out[m.group(1)] = m.group(2).strip("'\"")
            return out
    return {}


def _resolution(reso, path: Path) -> int:
    r = [reso] * 3 if isinstance(reso, int) else list(reso)
    if len(r) != 3 or len(set(r)) != 1 or not all(isinstance(v, int) and v > 1 for v in r):
        raise InputError(path, f"its grid is {reso}; perfception's grids are cubes", FIX)
    return int(r[0])


#: the resolutions (``LitPlenoxel.reso``) of the releases' own configs, by layout:
#: CO3D's ``co3d_v1.gin`` / ``co3d_v2.gin`` and ScanNet's ``scannet.gin``
RELEASE_RESOLUTIONS = {"co3d": (128, 256), "scannet": (256, 256)}
#: ``LitPlenoxel.background_brightness`` in all three release configs
RELEASE_BRIGHTNESS = 0.5


def release_layout(folder: Path, path: Path, has_background: bool) -> str | None:
    """Which release a scene folder is from, by what ships beside its
    checkpoint: CO3D's ``last.ckpt`` with ``label_info.npz`` / ``class_info.txt``,
    ScanNet's ``data.ckpt`` with ``trans_info.npz``; a bare checkpoint by its
    name, and one with a background model is CO3D's (ScanNet's fits have none)."""
    if any((folder / n).is_file() for n in ("label_info.npz", "class_info.txt")):
        return "co3d"
    if any((folder / n).is_file() for n in TRANS_FILES):
        return "scannet"
    if path.name == "last.ckpt" or has_background:
        return "co3d"
    if path.name == "data.ckpt":
        return "scannet"
    return None


def release_resolution(path: Path, reso_list, reso_idx, voxel_index: np.ndarray, has_background: bool) -> int:
    """The grid's resolution: the config's ``reso`` list when the folder has
    one, else the release's own (:data:`RELEASE_RESOLUTIONS`), at
    ``reso_idx``; either way checked against the largest voxel index the
    checkpoint links (``links_idx < R^3``). Without a list or an index, the
    one candidate that the indices fit; refused in one line only when no
    candidate, or more than one, does."""
    top = int(voxel_index.max()) if len(voxel_index) else -1
    if voxel_index.size and voxel_index.min() < 0:
        raise InputError(path, "its model.links_idx holds negative voxel indices", FIX)
    folder = path.parent
    if isinstance(reso_list, (list, tuple)) and reso_list:
        lists, source = [[_resolution(v, path) for v in reso_list]], "its config's reso list"
    else:
        layout = release_layout(folder, path, has_background)
        names = [layout] if layout is not None else sorted(RELEASE_RESOLUTIONS)
        lists = [list(RELEASE_RESOLUTIONS[n]) for n in names]
        source = f"the {layout} release's resolutions" if layout is not None else "the releases' resolutions"
    indexed = isinstance(reso_idx, int) and not isinstance(reso_idx, bool) and reso_idx >= 0
    if indexed:
        if all(reso_idx >= len(rs) for rs in lists):
            shown = lists[0] if len(lists) == 1 else lists
            raise InputError(path, f"its reso_idx {reso_idx} is not one of {source} ({shown})", FIX)
        candidates = sorted({rs[reso_idx] for rs in lists if reso_idx < len(rs)})
        if len(candidates) == 1:
            r = candidates[0]
            if top >= r**3:
                raise InputError(
                    path,
                    f"it links voxel {top:,}, past the {r}^3 grid that reso_idx {reso_idx} of {source} gives",
                    "keep the scene folder's own config.gin (or args.txt) beside its checkpoint",
                )
            return r
    else:
        candidates = sorted({r for rs in lists for r in rs})
    fitting = [r for r in candidates if top < r**3]
    if len(fitting) == 1:
        return fitting[0]
    raise InputError(
        folder,
        "cannot tell the grid's resolution: no reso_idx in the checkpoint, no config.gin or args.txt, and its voxel "
        f"indices fit {', '.join(f'{r}^3' for r in fitting) or 'none'} of {source}",
        "keep the scene folder's config.gin (or args.txt) beside its checkpoint",
    )


def _dequantized(ckpt: dict, key: str, value: torch.Tensor) -> np.ndarray:
    """A tensor, dequantised when the checkpoint holds its min and scale."""
    lo, scale = ckpt.get(f"{key}_min"), ckpt.get(f"{key}_scale")
    if lo is None or scale is None:
        return value.float().numpy()
    return (value.float() * torch.as_tensor(scale).float() + torch.as_tensor(lo).float()).numpy()


def _frame(ckpt: dict, folder: Path, scan_center=None) -> Normalization:
    """world -> the checkpoint's cube: ours when we wrote it, else ScanNet's
    ``trans_info`` (``unit = scene_scale (T x - pcd_mean)``, ``T`` rigid),
    else the normalised frame itself.

    A ``trans_info`` without ``pcd_mean`` is read as the authors' label
    transfer reads it (``unit = scene_scale R (x - c)``, ``c`` the centroid
    of the scan's label mesh): ``scan_center`` is that centroid when known."""
    if "perfception_world_to_cube" in ckpt:
        return Normalization.from_matrix(np.asarray(ckpt["perfception_world_to_cube"], np.float64))
    for name in TRANS_FILES:
        if (folder / name).is_file():
            t = read_npz(folder / name, "ScanNet transform", FIX, required=("T", "scene_scale"))
            T = np.asarray(t["T"], np.float64)
            if T.shape not in ((3, 3), (4, 4)):
                raise InputError(folder / name, f"its T is {T.shape}, not a 4x4 or 3x3 transform", FIX)
            rot = T[:3, :3]
            if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4):
                raise InputError(folder / name, "its T is not a rotation (it has a scale or a shear)", FIX)
            scale = float(np.asarray(t["scene_scale"]).reshape(-1)[0])
            if not scale > 0:
                raise InputError(folder / name, f"its scene_scale is {scale}", FIX)
            u, _, vt = np.linalg.svd(rot)
            rot = u @ vt
            if "pcd_mean" in t:  # unit = s (R x + t - m) = s R (x - R^T (m - t))
                shift = T[:3, 3] if T.shape == (4, 4) else np.zeros(3)
                center = rot.T @ (np.asarray(t["pcd_mean"], np.float64).reshape(3) - shift)
            else:
                center = np.zeros(3) if scan_center is None else np.asarray(scan_center, np.float64).reshape(3)
            return Normalization(center, 1.0 / scale, rot)
    return Normalization(np.zeros(3), 1.0)


LABEL_INFO = "label_info.npz"
#: the CO3D loader holds out every tenth frame (``i_test = i_all[::10]``)
RELEASE_TEST_EVERY = 10


#: what the authors' loader saves there (``np.savez`` of its ``label_info`` dict): dtype kinds and dimensions
LABEL_INFO_FIELDS = {
    "T": ("iuf", 2),
    "sscale": ("iuf", 0),
    "class_label": ("US", 0),
    "extrinsics": ("iuf", 3),
    "intrinsics": ("iuf", 3),
    "image_sizes": ("iuf", 2),
}


def read_label_info(folder: Path) -> dict | None:
    """A CO3D release's ``label_info.npz`` (the authors' ``load_co3d_data``):
    the similarity that normalised the capture (``T`` 4x4 rigid, ``sscale``:
    ``unit = sscale (T[:3, :3] x + T[:3, 3])``), the cameras in that frame
    (``extrinsics`` (N, 4, 4) OpenCV camera-to-world, ``intrinsics`` (N, 4, 4)
    in pixels, ``image_sizes`` (N, 2) as height, width) and ``class_label``.
    None without one; a damaged one is refused in one line."""
    path = folder / LABEL_INFO
    if not path.is_file():
        return None
    fix = "restore the release's label_info.npz (or move it away to read the scene in its normalised frame)"
    d = read_npz(path, "CO3D release's label_info", fix, required=("T", "sscale"), fields=LABEL_INFO_FIELDS)
    T = np.asarray(d["T"], np.float64)
    scale = float(d["sscale"])
    if (
        T.shape != (4, 4)
        or not np.all(np.isfinite(T))
        or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)
    ):
        raise InputError(path, "its T is not a 4x4 rigid transform", fix)
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(path, f"its sscale is {scale}, not a positive number", fix)
    info = {"T": T, "sscale": scale, "cameras": [], "class_label": None}
    if "class_label" in d:
        info["class_label"] = str(d["class_label"])
    if all(k in d for k in ("extrinsics", "intrinsics", "image_sizes")):
        e, k, hw = (np.asarray(d[n], np.float64) for n in ("extrinsics", "intrinsics", "image_sizes"))
        n = len(e)
        if e.shape != (n, 4, 4) or k.shape[0] != n or k.shape[1:] not in ((4, 4), (3, 3)) or hw.shape != (n, 2):
            raise InputError(
                path,
                f"its cameras do not fit together (extrinsics {e.shape}, intrinsics {k.shape}, image_sizes {hw.shape})",
                fix,
            )
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(k)) and np.all(hw >= 1)):
            raise InputError(path, "its cameras hold non-finite numbers or empty images", fix)
        info["cameras"] = [_world_camera(e[i], k[i], hw[i], T, scale) for i in range(n)]
    return info


def _world_camera(c2w_unit: np.ndarray, K: np.ndarray, hw: np.ndarray, T: np.ndarray, scale: float) -> Camera:
    """A release camera (normalised frame, pixel centres at +0.5) in the capture's world, our pixel convention."""
    rot, shift = T[:3, :3], T[:3, 3]
    c2w = np.eye(4)
    c2w[:3, :3] = rot.T @ c2w_unit[:3, :3]
    c2w[:3, 3] = rot.T @ (c2w_unit[:3, 3] / scale - shift)
    h, w = int(round(hw[0])), int(round(hw[1]))
    return Camera(w, h, K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5, c2w)


def _label_info_frame(info: dict) -> Normalization:
    """world -> the release's cube for ``unit = s (R x + t)``: ``R (x - c) / r`` with ``c = -R^T t``, ``r = 1 / s``."""
    rot, shift = info["T"][:3, :3], info["T"][:3, 3]
    u, _, vt = np.linalg.svd(rot)
    rot = u @ vt
    return Normalization(-rot.T @ shift, 1.0 / info["sscale"], rot)


def read_perfception_checkpoint(src, scan_center=None) -> SceneFile:
    """A release scene folder (or its checkpoint) as a :class:`SceneFile`
    (``scan_center``: see :func:`_frame`)."""
    path = find_checkpoint(Path(src))
    folder = path.parent
    ckpt = load_foreign_state(path, "PeRFception checkpoint", FIX)
    sd = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not isinstance(sd, dict) or "model.density_data" not in sd or "model.sh_data" not in sd:
        raise InputError(path, "is not a PeRFception Plenoxel checkpoint (no model.density_data / model.sh_data)", FIX)
    config = read_config(folder)
    reso_list = ckpt.get("perfception_reso_list") or config.get("reso")
    if "model.links" in sd:  # a checkpoint saved without the authors' links compression
        links = sd["model.links"].numpy()
        r = _resolution(list(links.shape), path)
        flat = np.flatnonzero(links.reshape(-1) >= 0)
        voxel_index = np.empty(len(flat), np.int64)
        rows = links.reshape(-1)[flat].astype(np.int64)
        if len(rows) and (rows.max() >= len(flat) or rows.min() < 0):
            raise InputError(path, "its links point past its data rows", FIX)
        voxel_index[rows] = flat
    else:
        if "model.links_idx" not in sd:
            raise InputError(path, "holds neither model.links_idx nor model.links", FIX)
        voxel_index = sd["model.links_idx"].long().numpy().reshape(-1)
        has_bg_data = "model.background_data" in sd and sd["model.background_data"].numel() > 0
        r = release_resolution(path, reso_list, ckpt.get("reso_idx"), voxel_index, has_bg_data)
    has_bg = "model.background_data" in sd and sd["model.background_data"].numel() > 0
    # LitPlenoxel's default is 1.0; every release config sets 0.5 (a folder without its config is a release's)
    default = 1.0 if config or release_layout(folder, path, has_bg) is None else RELEASE_BRIGHTNESS
    brightness = float(config.get("background_brightness", default))
    label_info = read_label_info(folder) if "perfception_world_to_cube" not in ckpt else None
    frame = _label_info_frame(label_info) if label_info is not None else _frame(ckpt, folder, scan_center)
    n = len(voxel_index)
    density = _dequantized(ckpt, "model.density_data", sd["model.density_data"]).reshape(n, -1)
    if density.shape != (n, 1):
        raise InputError(path, f"holds {density.shape} densities for {n} voxel links", FIX)
    arrays = Svox2Arrays(
        resolution=r,
        voxel_index=voxel_index,
        # the releases' density is per unit of their normalised cube; svox2's arrays count per world unit
        density=(density[:, 0] / frame.radius).astype(np.float32),
        sh=_dequantized(ckpt, "model.sh_data", sd["model.sh_data"]).reshape(n, -1),
        frame=frame,
        background_links=sd["model.background_links"].numpy() if has_bg and "model.background_links" in sd else None,
        background_data=_dequantized(ckpt, "model.background_data", sd["model.background_data"]) if has_bg else None,
        brightness=float(ckpt.get("perfception_brightness", brightness)),
    )
    if has_bg and arrays.background_links is None:
        raise InputError(path, "holds background data but no model.background_links", FIX)
    scene = scene_from_svox2(arrays, path, FIX, {"source": "perfception", "checkpoint": str(path), **_plain(config)})
    if label_info is not None:
        _take_label_info(scene, label_info)
    try:
        _take_our_extras(scene, ckpt, path)
    except (ValueError, TypeError, KeyError, AttributeError, IndexError) as e:  # JSON or arrays that do not fit
        raise InputError(
            path, f"its perfception extras (background, cameras, options) cannot be read ({type(e).__name__}: {e})", FIX
        ) from None
    return scene


def _take_label_info(scene: SceneFile, info: dict) -> None:
    """The capture's own cameras (every tenth held out, as the authors'
    loader holds them out) and class, in the scene's world frame."""
    cams = info["cameras"]
    test = set(range(0, len(cams), RELEASE_TEST_EVERY))
    scene.train_cameras = [c for i, c in enumerate(cams) if i not in test]
    scene.test_cameras = [c for i, c in enumerate(cams) if i in test]
    scene.train_names = [f"{i:04d}" for i in range(len(cams)) if i not in test]
    scene.test_names = [f"{i:04d}" for i in sorted(test)]
    if info["class_label"] is not None:
        scene.config = {**scene.config, "class_label": info["class_label"]}


def _plain(config: dict) -> dict:
    return {f"release.{k}": v for k, v in config.items() if isinstance(v, (int, float, str, bool, list))}


def _take_our_extras(scene: SceneFile, ckpt: dict, path: Path) -> None:
    """What a checkpoint of ours holds beside the authors' layout: the
    background model as we hold it (no resampling) and the cameras."""
    extra = ckpt.get("perfception_background")
    if isinstance(extra, dict):
        arrays = {k: np.asarray(v.numpy() if torch.is_tensor(v) else v) for k, v in extra.items() if k != "desc"}
        scene.background = json.loads(extra["desc"])
        scene.background_model = background_from_arrays(path, scene.background, arrays)
    cams = ckpt.get("perfception_cameras")
    if isinstance(cams, dict):
        arrays = {k: v.numpy() for k, v in cams.items() if torch.is_tensor(v)}
        scene.train_cameras = cameras_from_arrays(arrays, "train")
        scene.test_cameras = cameras_from_arrays(arrays, "test")
        scene.train_names = json.loads(cams.get("train_names", "[]"))
        scene.test_names = json.loads(cams.get("test_names", "[]"))
    if isinstance(ckpt.get("perfception_config"), str):
        scene.config = json.loads(ckpt["perfception_config"])
        scene.metrics = json.loads(ckpt.get("perfception_metrics", "{}"))


def write_perfception_checkpoint(scene: SceneFile, out: Path, layout: str = "co3d", quantize: bool = True) -> Path:
    """Write ``scene`` into the folder ``out`` in the releases' layout
    (``layout`` ``co3d``: ``last.ckpt`` + ``config.gin``; ``scannet``:
    ``data.ckpt`` + ``args.txt`` + ``trans_info.npz``), in the normalised
    frame the authors' code renders in (center 0, radius 1). Returns the
    checkpoint's path."""
    if layout not in ("co3d", "scannet"):
        raise ValueError(f"layout is 'co3d' or 'scannet', not {layout!r}")
    if not scene.grid.normalization.is_cube:
        raise InputError(
            out,
            f"cannot hold this scene's box grid (half extents {scene.grid.normalization.radii.tolist()}): "
            "PeRFception's checkpoints are cubes of radius 1",
            "convert it --to svox2, which keeps a per-axis radius",
        )
    a, world_to_svox2 = svox2_from_scene(scene)
    # the authors' cube has radius 1: our density per unit of the cube, and the
    # world -> cube map is the scene's turned frame scaled by 1 / radius
    radius = a.frame.radius
    world_to_cube = np.diag([1 / radius, 1 / radius, 1 / radius, 1.0]) @ world_to_svox2
    r = a.resolution
    sh = torch.from_numpy(a.sh)
    state_dict = {
        "model.links_idx": torch.from_numpy(a.voxel_index.astype(np.int64)),
        "model.density_data": torch.from_numpy((a.density * radius).astype(np.float32)[:, None]),
        "model.basis_data": torch.empty(0, 0, 0, 0),
        "model.background_data": torch.empty(0, 0, 0),
    }
    ckpt: dict = {
        "epoch": 0,
        "global_step": int(scene.metrics.get("steps", 0) or 0),
        "pytorch-lightning_version": LIGHTNING_VERSION,
        "reso_idx": 0,
        "perfception_reso_list": [[r, r, r]],
        "perfception_world_to_cube": torch.from_numpy(world_to_cube),
        "perfception_brightness": float(a.brightness),
        "perfception_config": json.dumps(scene.config),
        "perfception_metrics": json.dumps(scene.metrics),
        "perfception_cameras": {
            **{k: torch.from_numpy(v) for k, v in camera_arrays(scene.train_cameras, "train").items()},
            **{k: torch.from_numpy(v) for k, v in camera_arrays(scene.test_cameras, "test").items()},
            "train_names": json.dumps(scene.train_names),
            "test_names": json.dumps(scene.test_names),
        },
    }
    _store(ckpt, state_dict, "model.sh_data", sh, quantize)
    bg = scene.background_model
    if bg is not None:
        state_dict["model.background_links"] = torch.from_numpy(a.background_links)
        _store(ckpt, state_dict, "model.background_data", torch.from_numpy(a.background_data), quantize)
        desc = {"type": "msi", "layers": bg.nlayers, "rows": bg.height, "brightness": bg.brightness}
        ours = {k: torch.from_numpy(np.asarray(v)) for k, v in background_arrays(bg).items()}
        ckpt["perfception_background"] = {**ours, "desc": json.dumps(desc)}
    ckpt["state_dict"] = state_dict
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = "last.ckpt" if layout == "co3d" else "data.ckpt"
    save_foreign_state(out / name, ckpt)
    nl = 0 if bg is None else bg.nlayers
    rows = 0 if bg is None else bg.height
    if layout == "co3d":
        write_text_atomic(
            out / "config.gin",
            "# Parameters for LitPlenoxel (written by perfception: the grid's resolution and background)\n"
            f"LitPlenoxel.reso = [[{r}, {r}, {r}]]\nLitPlenoxel.background_brightness = {a.brightness}\n"
            f"LitPlenoxel.background_nlayers = {nl}\nLitPlenoxel.background_reso = {rows}\nLitPlenoxel.quantize = "
            f"{quantize}\n",
        )
    else:
        write_text_atomic(out / "args.txt", f"reso = [[{r}, {r}, {r}]]\nbackground_nlayers = {nl}\n")
        # unit = scene_scale (T x - pcd_mean) with T the rotation: pcd_mean = R c
        t = np.eye(4)
        t[:3, :3] = world_to_svox2[:3, :3]
        savez_atomic(out / "trans_info.npz", T=t, pcd_mean=-world_to_svox2[:3, 3], scene_scale=np.array(1.0 / radius))
    return out / name


def _store(ckpt: dict, state_dict: dict, key: str, x: torch.Tensor, quantize: bool) -> None:
    """``x`` under ``key`` in the state dict: uint8 with its top-level
    ``key_min`` / ``key_scale`` when quantised (the authors' layout)."""
    if quantize:
        state_dict[key], ckpt[f"{key}_min"], ckpt[f"{key}_scale"] = _quantize(x)
    else:
        state_dict[key] = x


def _quantize(x: torch.Tensor, eps: float = 1e-12):
    """The authors' 8-bit quantisation: per column over the rows, ``scale =
    (max - min) / 255``, ``q = round((x - min) / (scale + eps))``."""
    lo = x.min(dim=0, keepdim=True)[0] if len(x) else torch.zeros((1, *x.shape[1:]))
    hi = x.max(dim=0, keepdim=True)[0] if len(x) else torch.zeros((1, *x.shape[1:]))
    scale = (hi - lo) / 255.0
    q = torch.round((x - lo) / (scale + eps)).clamp(0, 255).to(torch.uint8)
    return q, lo, scale


def init_grid_from_release(folder: Path, scene: SceneFile) -> OccupancyGrid | None:
    """ScanNet's ``thick.npy`` (or ``init.npy``): the voxels its fit started
    from, at its first resolution, as our occupancy grid; None without one."""
    for name in ("thick.npy", "init.npy"):
        p = folder / name
        if p.is_file():
            idx = np.load(p, allow_pickle=False)
            config = read_config(folder)
            reso = config.get("reso") or [[scene.grid.resolution] * 3]
            r = _resolution(reso[0], p)
            if idx.ndim != 2 or idx.shape[1] != 3 or (len(idx) and (idx.min() < 0 or idx.max() >= r)):
                raise InputError(p, f"is not a list of voxel coordinates in a {r}^3 grid", FIX)
            idx = idx.astype(np.int64)
            if scene.background_model is not None:  # the scene's axes are turned (see .svox2_grid)
                idx = idx[:, [2, 0, 1]]
            unique = np.unique(linear_index(idx, r))
            return OccupancyGrid(r, grid_coords(unique, r).astype(np.int16), scene.grid.normalization)
    return None
