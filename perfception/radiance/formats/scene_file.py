"""The fitted-scene file: one self-contained ``scene.npz`` per scene.

It renders on its own, without the source data. Format version 2
(``numpy.savez_compressed``; every array named here is required, the
``bg_*`` arrays when the background is a model):

===================== ================ =======================================================
key                   dtype / shape    meaning
===================== ================ =======================================================
format                str              ``"perfception-plenoxel"``
format_version        int              2 (version 1, the same without a background model, still loads)
resolution            int              R: voxels per axis of the grid over [-1, 1]^3
world_to_unit         f8 (4, 4)        similarity world -> [-1, 1]^3 (unit = (x - c) / r)
world_to_grid         f8 (4, 4)        world -> grid coordinates, voxel centres at integers
                                       (world_to_unit then a per-axis scale: R/2 for a cube,
                                       R/2 / aspect for a box)
voxel_index           int32 (N,)       occupied voxels as ``x * R^2 + y * R + z``, ascending
density               f4 or f2 (N,)    raw density per unit length of [-1, 1]^3 (ReLU when rendering)
sh_quantized          uint8 (N, 27)    SH coefficients, channel-major (R0..R8, G0..G8, B0..B8)
sh_min, sh_scale      f4 (27,)         dequantise: ``sh = q * sh_scale + sh_min`` (per channel)
background            str (JSON)       ``{"type": "constant", "color": [r, g, b]}``, or the background
                                       model ``{"type": "msi", "layers": L, "rows": H, "brightness": b}``
bg_texel_index        int32 (M,)       the model's kept texels as ``(layer * H + row) * 2H + column``, ascending
bg_color_quantized    uint8 (M, 3)     their degree-0 colour coefficients (colour = max(0, C0 c + 0.5))
bg_color_min, ..scale f4 (3,)          dequantise as the SH: ``c = q * scale + min``
bg_density            f2 (M,)          their raw density (see :mod:`.background`); the others are dropped (0)
train_c2w, test_c2w   f8 (F, 4, 4)     cameras, camera-to-world, OpenCV axes, world frame of the data
                                       (training cameras as fitted: aligned when the fit aligned them)
train_intrinsics ...  f8 (F, 4)        fx fy cx cy (pixels, centre of pixel (0, 0) at 0); also
                                       ``*_size`` int64 (F, 2) width height, ``*_distortion`` f8 (F, 5)
test_aligned_*,       (as test_*)      optional: the held-out cameras at the fit's other evaluation poses,
test_interpolated_*                    each aligned to its photograph (``align.eval``), or moved by the
                                       training cameras' interpolated corrections (``align.interpolate``)
train_names, ...      str (JSON)       source frame names
config, metrics       str (JSON)       the fit's resolved config and its metrics
===================== ================ =======================================================

SH (and background colours) are quantised as the reference does: per
channel ``scale = (max - min) / 255`` and ``q = round((x - min) / scale)``. Loading checks the format,
version, shapes and ranges; a truncated or foreign file is a clear error.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ...errors import InputError
from ...geometry.camera import Camera, Distortion
from ...geometry.normalization import Normalization
from ...geometry.voxel_index import grid_coords, linear_index
from ...io import npz_scalar, read_npz, savez_atomic
from ...resources import require_memory
from ..grid.memory import grid_bytes
from ..grid.plenoxel_grid import PlenoxelGrid
from ..render.background import Background

FORMAT = "perfception-plenoxel"
FORMAT_VERSION = 2
#: the versions :func:`load_scene` reads
READABLE_VERSIONS = (1, 2)


@dataclass
class SceneFile:
    """A fitted scene as stored: the grid (dequantised), cameras, background, config and metrics.

    ``background`` describes the background (see the module docstring);
    ``background_model`` is the model itself when it is one (dequantised), else None.
    ``test_cameras`` are the held-out cameras as recorded; ``refined_test_cameras``
    holds them at the fit's other evaluation poses, by protocol (:data:`REFINED_POSES`),
    where the fit evaluated them (same order, names and intrinsics)."""

    grid: PlenoxelGrid
    background: dict
    train_cameras: list = field(default_factory=list)
    test_cameras: list = field(default_factory=list)
    train_names: list = field(default_factory=list)
    test_names: list = field(default_factory=list)
    config: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    background_model: Background | None = None
    refined_test_cameras: dict = field(default_factory=dict)

    @property
    def near_clip(self) -> float:
        """The fit's near clip: rays start at this share of each camera's
        distance to the cube centre (``views.near_clip`` of the fit's options;
        at the top in files written before they were nested; 0 for none)."""
        views = self.config.get("views")
        value = views.get("near_clip") if isinstance(views, dict) else self.config.get("near_clip")
        return float(value or 0.0)


def camera_to_tensors(cameras: Sequence[Camera]) -> dict:
    """Cameras as arrays (for scene files): c2w (F, 4, 4), intrinsics (F, 4)
    fx fy cx cy, size (F, 2) w h, distortion (F, 5)."""
    return {
        "c2w": np.stack([c.c2w for c in cameras]) if cameras else np.zeros((0, 4, 4)),
        "intrinsics": np.array([[c.fx, c.fy, c.cx, c.cy] for c in cameras]).reshape(-1, 4),
        "size": np.array([[c.width, c.height] for c in cameras], dtype=np.int64).reshape(-1, 2),
        "distortion": np.array(
            [c.distortion.as_array() if c.distortion is not None else np.zeros(5) for c in cameras]
        ).reshape(-1, 5),
    }


def cameras_from_tensors(c2w, intrinsics, size, distortion) -> list:
    """The cameras :func:`camera_to_tensors` stored."""
    return [
        Camera(
            int(size[i, 0]), int(size[i, 1]), *map(float, intrinsics[i]), c2w[i], Distortion(*map(float, distortion[i]))
        )
        for i in range(len(c2w))
    ]


#: the evaluation poses a scene file may hold beside the recorded test cameras:
#: ``aligned`` (each camera aligned to its own photograph) and ``interpolated``
#: (moved by the training cameras' corrections, no held-out photograph used)
REFINED_POSES = ("aligned", "interpolated")


#: Rows quantised per pass: bounds the float temporaries (a 256^3 object grid
#: has millions of rows; its SH alone are hundreds of MB).
_QUANT_CHUNK = 1 << 18


def quantize_sh(sh: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 27) float -> uint8 codes, per-channel min and scale."""
    if len(sh) == 0:
        return np.zeros((0, sh.shape[1]), np.uint8), np.zeros(sh.shape[1], np.float32), np.ones(sh.shape[1], np.float32)
    lo = sh.min(0).astype(np.float32)
    hi = sh.max(0).astype(np.float32)
    scale = ((hi - lo) / 255.0).astype(np.float32)
    safe = np.where(scale > 0, scale, 1.0).astype(np.float32)
    q = np.empty(sh.shape, np.uint8)
    for s in range(0, len(sh), _QUANT_CHUNK):
        q[s : s + _QUANT_CHUNK] = np.clip(np.round((sh[s : s + _QUANT_CHUNK] - lo) / safe), 0, 255)
    return q, lo, scale


def dequantize_sh(q: np.ndarray, lo: np.ndarray, scale: np.ndarray) -> np.ndarray:
    out = np.empty(q.shape, np.float32)
    for s in range(0, len(q), _QUANT_CHUNK):
        out[s : s + _QUANT_CHUNK] = q[s : s + _QUANT_CHUNK].astype(np.float32) * scale[None] + lo[None]
    return out


def quantized_grid(grid: PlenoxelGrid, density_dtype: str = "float32") -> PlenoxelGrid:
    """The grid as it will be after saving and loading (for measuring quantisation loss)."""
    q, lo, sc = quantize_sh(grid.sh.cpu().numpy())
    dens = grid.density.cpu().numpy().astype(density_dtype).astype(np.float32)
    return grid.with_data(
        torch.from_numpy(dens).to(grid.device), torch.from_numpy(dequantize_sh(q, lo, sc)).to(grid.device)
    )


def background_arrays(bg: Background) -> dict:
    """The background model's arrays in a scene file: its active texels, their
    colours quantised like the SH, their densities as float16 when every one
    is finite and within 1e-3 relative there (fitted models), else float32
    (a converted release's layer densities reach far past float16's 65504)."""
    active = bg.active.reshape(-1).cpu().numpy()
    index = np.flatnonzero(active).astype(np.int32)
    q, lo, sc = quantize_sh(bg.color.reshape(-1, 3).cpu().numpy()[index])
    density = bg.density.reshape(-1).cpu().numpy()[index].astype(np.float32)
    with np.errstate(over="ignore"):
        half = density.astype(np.float16)
    fits = np.all(np.isfinite(half)) and np.allclose(half.astype(np.float32), density, rtol=1e-3, atol=1e-4)
    return dict(
        bg_texel_index=index,
        bg_color_quantized=q,
        bg_color_min=lo,
        bg_color_scale=sc,
        bg_density=half if fits else density,
    )


def background_from_arrays(path: Path, desc: dict, data: dict) -> Background:
    layers, rows = int(desc.get("layers", 0)), int(desc.get("rows", 0))
    keys = ("bg_texel_index", "bg_color_quantized", "bg_color_min", "bg_color_scale", "bg_density")
    missing = [k for k in keys if k not in data]
    if layers < 2 or rows < 2 or missing:
        raise InputError(
            path,
            f"the background model is incomplete ({layers} layers, {rows} rows; missing {missing})",
            "fit it again",
        )
    n = layers * rows * 2 * rows
    require_memory(
        n * 21.0, f"the background model of {layers} layers of {rows}x{2 * rows} texels", path, "fit it again"
    )
    idx = data["bg_texel_index"].astype(np.int64)
    q, dens = data["bg_color_quantized"], data["bg_density"].astype(np.float32)
    if q.shape != (len(idx), 3) or dens.shape != (len(idx),) or (len(idx) and (idx.min() < 0 or idx.max() >= n)):
        raise InputError(path, "the background model's arrays are inconsistent", "the file is damaged; fit it again")
    color = np.zeros((n, 3), np.float32)
    density = np.zeros(n, np.float32)
    active = np.zeros(n, bool)
    color[idx] = dequantize_sh(q, data["bg_color_min"].astype(np.float32), data["bg_color_scale"].astype(np.float32))
    density[idx] = dens
    active[idx] = True
    shape = (layers, rows, 2 * rows)
    return Background(
        torch.from_numpy(color).view(*shape, 3),
        torch.from_numpy(density).view(shape),
        torch.from_numpy(active).view(shape),
        float(desc.get("brightness", 0.5)),
    )


def camera_arrays(cameras, prefix: str) -> dict:
    """``<prefix>_c2w``, ``_intrinsics``, ``_size``, ``_distortion`` arrays of cameras (see the module docstring)."""
    return {f"{prefix}_{k}": v for k, v in camera_to_tensors(cameras).items()}


def cameras_from_arrays(data: dict, prefix: str) -> list:
    """The cameras :func:`camera_arrays` wrote under ``prefix`` (none when absent)."""
    if f"{prefix}_c2w" not in data:
        return []
    return cameras_from_tensors(
        data[f"{prefix}_c2w"], data[f"{prefix}_intrinsics"], data[f"{prefix}_size"], data[f"{prefix}_distortion"]
    )


def quantized_background(bg: Background) -> Background:
    """The background model as it will be after saving and loading."""
    a = background_arrays(bg)
    desc = {"layers": bg.nlayers, "rows": bg.height, "brightness": bg.brightness}
    return background_from_arrays(Path("."), desc, a).to(bg.density.device)


def save_scene(path, scene: SceneFile, density_dtype: str = "float32") -> int:
    """Write the scene file atomically; returns its size in bytes."""
    g = scene.grid
    r = g.resolution
    index = linear_index(g.coords.cpu().numpy(), r)
    # The grid's rows are in row-major order (PlenoxelGrid's invariant): the
    # file's voxel_index comes out sorted without a sort.
    q, lo, sc = quantize_sh(g.sh.cpu().numpy())
    arrays = dict(
        format=np.array(FORMAT),
        format_version=np.array(FORMAT_VERSION),
        resolution=np.array(r),
        world_to_unit=g.normalization.world_to_unit,
        world_to_grid=g.world_to_grid,
        voxel_index=index.astype(np.int32),
        density=g.density.cpu().numpy().astype(density_dtype),
        sh_quantized=q,
        sh_min=lo,
        sh_scale=sc,
        background=np.array(json.dumps(scene.background)),
        train_names=np.array(json.dumps(scene.train_names)),
        test_names=np.array(json.dumps(scene.test_names)),
        config=np.array(json.dumps(scene.config)),
        metrics=np.array(json.dumps(scene.metrics)),
    )
    for kind, cams in scene.refined_test_cameras.items():
        if kind not in REFINED_POSES or len(cams) != len(scene.test_cameras):
            raise ValueError(f"refined test cameras {kind!r}: give one per test camera, under one of {REFINED_POSES}")
    sets = {"train": scene.train_cameras, "test": scene.test_cameras}
    sets.update({f"test_{k}": v for k, v in scene.refined_test_cameras.items()})
    for prefix, cams in sets.items():
        arrays.update(camera_arrays(cams, prefix))
    if scene.background_model is not None:
        bg = scene.background_model
        desc = {"type": "msi", "layers": bg.nlayers, "rows": bg.height, "brightness": bg.brightness}
        arrays["background"] = np.array(json.dumps(desc))
        arrays.update(background_arrays(bg))
    savez_atomic(path, **arrays)
    return Path(path).stat().st_size


REQUIRED = (
    "format",
    "format_version",
    "resolution",
    "world_to_unit",
    "world_to_grid",
    "voxel_index",
    "density",
    "sh_quantized",
    "sh_min",
    "sh_scale",
    "background",
    "config",
    "metrics",
)


#: each member's dtype kinds and dimensions (checked from the headers, before reading)
FIELDS = {
    "format": ("US", 0),
    "format_version": ("iu", 0),
    "resolution": ("iu", 0),
    "world_to_unit": ("f", 2),
    "world_to_grid": ("f", 2),
    "voxel_index": ("iu", 1),
    "density": ("f", 1),
    "sh_quantized": ("u", 2),
    "sh_min": ("f", 1),
    "sh_scale": ("f", 1),
    "background": ("US", 0),
    "train_names": ("US", 0),
    "test_names": ("US", 0),
    "config": ("US", 0),
    "metrics": ("US", 0),
    "*_c2w": ("f", 3),
    "*_intrinsics": ("f", 2),
    "*_size": ("iu", 2),
    "*_distortion": ("f", 2),
    "bg_texel_index": ("iu", 1),
    "bg_color_quantized": ("u", 2),
    "bg_color_min": ("f", 1),
    "bg_color_scale": ("f", 1),
    "bg_density": ("f", 1),
}


def load_scene(path, device="cpu") -> SceneFile:
    """Read and validate a scene file: format and version, shapes, ranges,
    every float array finite, and the grid's size against the memory it
    needs (a file claiming a huge resolution is refused before anything is
    allocated)."""
    from ...run.output import require_complete

    path = Path(path)
    fix = "pass a scene.npz written by apps/fit.py (the file may be damaged: fit the scene again)"
    require_complete(path, "scene file")
    data = read_npz(path, "perfception Plenoxel scene file", fix, FORMAT, READABLE_VERSIONS, REQUIRED, FIELDS)
    bad = [k for k, v in data.items() if v.dtype.kind in "fc" and not np.all(np.isfinite(v))]
    if bad:
        raise InputError(path, f"holds non-finite numbers (NaN or infinity) in {', '.join(bad)}", fix)
    r = npz_scalar(data, "resolution", "int", path, "scene file", fix)
    idx = data["voxel_index"].astype(np.int64)
    n = len(idx)
    if r < 2:
        raise InputError(path, f"claims a grid resolution of {r}", fix)
    require_memory(grid_bytes(r, n), f"the scene's {r}^3 grid of {n:,} voxels", path, "load it on a larger machine")
    dens = data["density"].astype(np.float32)
    q = data["sh_quantized"]
    if idx.ndim != 1 or dens.shape != (n,) or q.shape != (n, 27) or q.dtype != np.uint8:
        raise InputError(
            path,
            f"inconsistent arrays (R={r}, {n} voxel indices, density {dens.shape}, sh {q.shape} {q.dtype})",
            "the file is damaged; fit the scene again",
        )
    if n and (idx.min() < 0 or idx.max() >= r**3 or np.any(np.diff(idx) <= 0)):
        raise InputError(
            path, "voxel indices are out of range or not strictly ascending", "the file is damaged; fit the scene again"
        )
    lo, sc = data["sh_min"].astype(np.float32), data["sh_scale"].astype(np.float32)
    if lo.shape != (27,) or sc.shape != (27,) or np.any(sc < 0):
        raise InputError(
            path, "SH quantisation ranges or densities are invalid", "the file is damaged; fit the scene again"
        )
    try:
        return _scene_from_arrays(path, data, r, idx, dens, q, lo, sc, device)
    except InputError:
        raise
    except (
        ValueError,
        KeyError,
        TypeError,
        IndexError,
        AttributeError,
    ) as e:  # shapes or JSON that do not fit together
        raise InputError(path, f"its arrays do not fit together ({type(e).__name__}: {e})", fix) from None


def _scene_from_arrays(path: Path, data: dict, r: int, idx, dens, q, lo, sc, device) -> SceneFile:
    coords = grid_coords(idx, r)
    # a box grid (svox2's per-axis radius) stretches the grid, not the unit frame
    norm = Normalization.from_matrix(data["world_to_unit"]).with_grid(data["world_to_grid"], r)
    grid = PlenoxelGrid.from_coords(
        r, coords, norm, dens=torch.from_numpy(dens), sh=torch.from_numpy(dequantize_sh(q, lo, sc))
    ).to(device)

    def cams(prefix):
        return cameras_from_arrays(data, prefix)

    def js(key, default):
        value = json.loads(str(data[key])) if key in data else default
        if not isinstance(value, type(default)):
            raise InputError(
                path,
                f"its {key!r} is {type(value).__name__}, not {type(default).__name__}",
                "the file is damaged; fit the scene again",
            )
        return value

    background = js("background", {"type": "constant", "color": [0, 0, 0]})
    model = background_from_arrays(path, background, data).to(device) if background.get("type") == "msi" else None
    return SceneFile(
        grid,
        background,
        cams("train"),
        cams("test"),
        js("train_names", []),
        js("test_names", []),
        js("config", {}),
        js("metrics", {}),
        model,
        _refined_test_cameras(path, cams, len(data.get("test_c2w", ()))),
    )


def _refined_test_cameras(path: Path, cams, count: int) -> dict:
    out = {k: cams(f"test_{k}") for k in REFINED_POSES}
    out = {k: v for k, v in out.items() if v}
    for kind, c in out.items():
        if len(c) != count:
            raise InputError(
                path,
                f"holds {len(c)} {kind} test cameras for {count} test cameras",
                "the file is damaged; fit it again",
            )
    return out
