"""svox2's grid (the official Plenoxels code, svox2 @ ee80e2c), to and from
our scenes: its ``SparseGrid.save`` file here, and the arrays the
PeRFception checkpoints hold (:mod:`.perfception_checkpoint`) through the
same :class:`Svox2Arrays`.

svox2's ``.npz``:

=================== ========================= ================================================
key                 dtype / shape             meaning
=================== ========================= ================================================
radius, center      f4 (3,)                   the box: ``unit = (world - center) / radius`` per axis
links               int32 (Rx, Ry, Rz)        the data row of each voxel, -1 where empty
density_data        f4 (N, 1)                 density per world unit of length
sh_data             f2 (N, 3 B)               coefficients, R block, G block, B block of B each
basis_type          int                       1: spherical harmonics (4: learned texture, 255: MLP)
background_links    int32 (2 H, H)            optional: the MSI's texels (longitude, latitude)
background_data     f4 (M, L, 4)              optional: degree-0 colour (3) and density per layer
=================== ========================= ================================================

Both grids put voxel centres at ``grid = (unit + 1) R / 2 - 0.5``, sample every
half voxel from where a ray enters the box ``[-0.5, R - 0.5]^3``, interpolate
trilinearly and colour with ``max(0, SH . Y(d) + 0.5)``, so the foreground
converts exactly: rows are reordered into our row-major order, the density
is scaled from svox2's per world unit to ours per unit of the cube
(``ours = svox2 x radius``), a basis of degree 0 or 1 is padded to degree 2.
Cubic grids are read, with one radius or one per axis (a box: ours keeps
the largest as its radius and the ratios as the normalisation's ``aspect``;
see :mod:`perfception.geometry.normalization`); other bases (degree 3 and 4,
learned textures, MLPs), grids of unequal voxel counts per axis, and a box
with a background model (whose MSI svox2's CPU code cannot check) are
refused with the reason.

svox2 has no rotation between its world and its cube, and its MSI's poles
lie along its y axis (longitude ``atan2(x, z)``) where ours lie along z
(longitude ``atan2(y, x)``). A scene with a background model is therefore
held in axes turned by :data:`SVOX2_TO_OURS` (ours ``(x, y, z)`` = svox2's
``(z, x, y)``, a rotation: the grid is re-indexed and the SH rotated, nothing
resampled). What does not convert exactly is the background model (see
``radiance/DESIGN.md``): svox2 reads its texels half a texel away from ours
(texel ``i`` at coordinate ``i`` there, ``i + 0.5`` here), reads each shell
at the midpoint between two sample spheres where ours reads it on the outer
one, and scales the background's optical depth by the ray's length between
shells where ours uses ``1/r`` between them; texels are resampled
bilinearly and densities scaled per layer at the layer's radius.

Written files also hold ``perfception_world_to_svox2`` (4x4): the rigid map
from the scene's world frame into the file's, by which cameras are carried
over (svox2 ignores keys it does not know); reading such a file puts the
scene back in its own world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ...errors import InputError
from ...geometry.normalization import Normalization
from ...geometry.voxel_index import grid_coords, linear_index
from ...io import atomic_file, npz_scalar, read_npz
from ...resources import require_memory
from ..grid.memory import grid_bytes
from ..grid.plenoxel_grid import PlenoxelGrid
from ..grid.sh import SH_DIM, rotate_sh
from ..render.background import BACKGROUND_DELTA, Background, sample_radii
from .scene_file import SceneFile

#: svox2's basis-type code of spherical harmonics
BASIS_SH = 1
#: ours (x, y, z) = svox2's (z, x, y): puts svox2's MSI pole axis (y) on ours (z)
SVOX2_TO_OURS = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
WORLD_KEY = "perfception_world_to_svox2"
SVOX2_FIX = "pass a grid saved by svox2's SparseGrid.save (spherical harmonics of degree 0-2, a cubic grid)"


@dataclass
class Svox2Arrays:
    """A grid as svox2 holds it.

    Attributes:
        resolution: R (a cube of R^3 voxels).
        voxel_index: (N,) int64: data row ``k`` is voxel ``voxel_index[k]``
            (``x R^2 + y R + z`` in svox2's axes).
        density: (N,) float32, per world unit of length.
        sh: (N, 3 B) float32, R, G and B blocks of B = 1, 4 or 9 coefficients.
        frame: world -> svox2's cube (center, radius and, for a scan
            normalised by a rotation, that rotation).
        background_links: (2 H, H) int32, or None without a background model.
        background_data: (M, L, 4) float32 (colour coefficient, density), or None.
        brightness: what is left behind the grid and the background.
    """

    resolution: int
    voxel_index: np.ndarray
    density: np.ndarray
    sh: np.ndarray
    frame: Normalization
    background_links: np.ndarray | None = None
    background_data: np.ndarray | None = None
    brightness: float = 1.0


def check_svox2_arrays(a: Svox2Arrays, path: Path, fix: str) -> None:
    """Refuse arrays that do not make a grid we can hold (naming ``path``)."""
    r, n = a.resolution, len(a.density)
    if a.density.shape != (n,) or a.sh.ndim != 2 or len(a.sh) != n or a.sh.shape[1] % 3:
        raise InputError(path, f"density {a.density.shape} and SH {a.sh.shape} do not fit together", fix)
    dim = a.sh.shape[1] // 3
    if dim not in (1, 4, 9):
        degree = math.isqrt(dim) - 1 if math.isqrt(dim) ** 2 == dim else None
        raise InputError(
            path,
            f"holds SH of {dim} coefficients a channel (degree {degree}); perfception reads degree 0 to 2",
            "refit with sh_dim 9 (or fewer)",
        )
    require_memory(grid_bytes(r, n), f"the {r}^3 grid of {n:,} voxels", path)
    idx = a.voxel_index
    if idx.shape != (n,) or (n and (idx.min() < 0 or idx.max() >= r**3 or len(np.unique(idx)) != n)):
        raise InputError(path, f"its voxel links are out of the {r}^3 grid or repeat", fix)
    bad = [k for k, v in (("density", a.density), ("SH", a.sh)) if not np.all(np.isfinite(v))]
    if a.background_data is not None and not np.all(np.isfinite(a.background_data)):
        bad.append("background")
    if bad:
        raise InputError(path, f"holds non-finite numbers in its {', '.join(bad)}", fix)


def scene_from_svox2(a: Svox2Arrays, path: Path, fix: str, config: dict | None = None) -> SceneFile:
    """The :class:`SceneFile` of svox2 arrays (in their world frame, no cameras)."""
    check_svox2_arrays(a, path, fix)
    n, dim = len(a.density), a.sh.shape[1] // 3
    order = np.argsort(a.voxel_index, kind="stable")  # our rows are in row-major voxel order
    coords = grid_coords(a.voxel_index[order], a.resolution)
    padded = np.zeros((n, 3, SH_DIM), np.float32)
    padded[:, :, :dim] = a.sh.reshape(n, 3, dim)
    sh = torch.from_numpy(padded.reshape(n, 27)[order])
    dens = torch.from_numpy((a.density[order] * a.frame.radius).astype(np.float32))
    turned = a.background_data is not None
    rotation = np.eye(3) if a.frame.rotation is None else np.asarray(a.frame.rotation, np.float64)
    if turned:  # our axes turned so the MSI's poles lie along our z
        coords = coords[:, [2, 0, 1]]
        sh = rotate_sh(sh.double(), SVOX2_TO_OURS).float()
        rotation = SVOX2_TO_OURS @ rotation
    identity = np.allclose(rotation, np.eye(3), atol=1e-12)
    aspect = a.frame.aspect
    if turned and aspect is not None:
        aspect = np.asarray(aspect)[[2, 0, 1]]
    norm = Normalization(a.frame.center, a.frame.radius, None if identity else rotation, aspect)
    grid = PlenoxelGrid.from_coords(a.resolution, coords, norm, dens=dens, sh=sh)
    model = background_from_svox2(a, path, fix) if turned else None
    background = {"type": "constant", "color": [float(a.brightness)] * 3}
    if model is not None:
        background = {"type": "msi", "layers": model.nlayers, "rows": model.height, "brightness": model.brightness}
    return SceneFile(grid, background, config=config or {}, background_model=model)


def svox2_from_scene(scene: SceneFile) -> tuple[Svox2Arrays, np.ndarray]:
    """The svox2 arrays of a scene, in its cube's frame (center 0, its radius,
    turned back by :data:`SVOX2_TO_OURS` when it has a background model), and
    the 4x4 rigid map from the scene's world into that frame."""
    g = scene.grid
    norm, r = g.normalization, g.resolution
    bg = scene.background_model
    turn = SVOX2_TO_OURS if bg is not None else np.eye(3)
    rot = turn.T @ (np.eye(3) if norm.rotation is None else np.asarray(norm.rotation, np.float64))
    world_to_svox2 = np.eye(4)
    world_to_svox2[:3, :3] = rot
    world_to_svox2[:3, 3] = -rot @ np.asarray(norm.center, np.float64)
    coords = g.coords.cpu().numpy()
    sh = g.sh.detach().cpu()
    if bg is not None:  # svox2 (x, y, z) = ours (y, z, x)
        coords = coords[:, [1, 2, 0]]
        sh = rotate_sh(sh.double(), turn.T).float()
    arrays = Svox2Arrays(
        resolution=r,
        voxel_index=linear_index(coords, r),
        density=(g.density.detach().cpu().numpy() / norm.radius).astype(np.float32),
        sh=sh.numpy().astype(np.float32),
        frame=Normalization(np.zeros(3), norm.radius, None, _svox2_aspect(norm.aspect, bg is not None)),
        brightness=float(scene.background.get("color", [1.0])[0]) if bg is None else bg.brightness,
    )
    if bg is not None:
        arrays.background_links, arrays.background_data = background_to_svox2(bg, norm.radius)
    return arrays, world_to_svox2


def _svox2_aspect(aspect, turned: bool):
    """A box's aspect in svox2's axes (ours turned by :data:`SVOX2_TO_OURS` when ``turned``)."""
    if aspect is None or not turned:
        return aspect
    return np.asarray(aspect)[[1, 2, 0]]


# --- the svox2 file -----------------------------------------------------------------------


#: the members this reader uses: dtype kinds and dimensions (``SparseGrid.save``'s)
SVOX2_FIELDS = {
    "links": ("iu", 3),
    "density_data": ("f", 2),
    "sh_data": ("f", 2),
    "basis_type": ("iu", 0),
    "radius": ("f", 1),
    "center": ("f", 1),
    "background_links": ("iu", 2),
    "background_data": ("f", 3),
    "background_brightness": ("f", 0),
    WORLD_KEY: ("f", 2),
}


def read_svox2(path) -> SceneFile:
    """A svox2 grid file as a :class:`SceneFile` in svox2's world frame (no
    cameras: svox2 keeps none), with its background model when it has one."""
    path = Path(path)
    data = read_npz(
        path, "svox2 grid file", SVOX2_FIX, required=("links", "density_data", "sh_data"), fields=SVOX2_FIELDS
    )
    basis = (
        npz_scalar(data, "basis_type", "int", path, "svox2 grid file", SVOX2_FIX) if "basis_type" in data else BASIS_SH
    )
    if basis != BASIS_SH:
        kind = {4: "a learned 3D texture", 255: "an MLP"}.get(basis, f"basis type {basis}")
        raise InputError(
            path, f"holds {kind} basis, not spherical harmonics", "convert a grid fitted with SH (basis_type 1)"
        )
    links = data["links"]
    if links.ndim != 3 or len(set(links.shape)) != 1:
        raise InputError(
            path, f"holds a {'x'.join(map(str, links.shape))} grid; perfception's grids are cubes", SVOX2_FIX
        )
    radius = data.get("radius", np.ones(3)).astype(np.float64).reshape(-1)
    center = data.get("center", np.zeros(3)).astype(np.float64).reshape(-1)
    if radius.shape != (3,) or center.shape != (3,) or not np.all(np.isfinite(radius)) or radius.min() <= 0:
        raise InputError(path, f"has radius {radius.tolist()}: a grid's radius is 3 positive numbers", SVOX2_FIX)
    box = np.ptp(radius) > 1e-6 * radius.max()
    flat = np.flatnonzero(links.reshape(-1) >= 0)
    rows = links.reshape(-1)[flat].astype(np.int64)
    n = len(data["density_data"])
    if len(rows) != n or (n and (rows.min() < 0 or rows.max() >= n or len(np.unique(rows)) != n)):
        raise InputError(path, f"its links point at {len(rows)} rows, not each of the {n} data rows once", SVOX2_FIX)
    voxel_index = np.empty(n, np.int64)
    voxel_index[rows] = flat
    has_bg = "background_data" in data and data["background_data"].size > 0
    if box and has_bg:
        raise InputError(
            path,
            f"has a per-axis radius {radius.tolist()} and a background model; perfception reads a box "
            "without a background only (svox2's CPU renderer, which checks the conversion, draws no background)",
            "save the grid without its background (grid.background_data = None) or with one radius",
        )
    arrays = Svox2Arrays(
        resolution=int(links.shape[0]),
        voxel_index=voxel_index,
        density=data["density_data"].astype(np.float32).reshape(n, -1)[:, 0],
        sh=data["sh_data"].astype(np.float32),
        frame=_file_frame(center, radius if box else float(radius[0]), data.get(WORLD_KEY), path),
        background_links=data["background_links"] if has_bg else None,
        background_data=data["background_data"].astype(np.float32) if has_bg else None,
        brightness=float(data["background_brightness"])
        if "background_brightness" in data
        else (0.5 if has_bg else 1.0),
    )
    return scene_from_svox2(arrays, path, SVOX2_FIX, {"source": "svox2", "file": str(path)})


def _file_frame(center: np.ndarray, radius, world_to_svox2, path: Path) -> Normalization:
    """world -> svox2's cube (``radius`` one number) or box (``radius`` (3,)):
    svox2's world, or, for a file we wrote, the world of the scene it came
    from (``unit = (A x - center) / radius`` with ``A`` = :data:`WORLD_KEY`,
    rigid: ``Q (x - Q^T (center - t)) / radius``)."""
    if np.ndim(radius):
        cube = _file_frame(center, float(np.max(radius)), world_to_svox2, path)
        return Normalization.box(cube.center, radius, cube.rotation)
    if world_to_svox2 is None:
        return Normalization(center, radius)
    a = np.asarray(world_to_svox2, np.float64)
    q, t = a[:3, :3], a[:3, 3]
    if a.shape != (4, 4) or not np.allclose(q @ q.T, np.eye(3), atol=1e-6) or not np.all(np.isfinite(a)):
        raise InputError(
            path,
            f"its {WORLD_KEY} is not a rigid 4x4 transform",
            "write the file again with apps/convert.py --to svox2",
        )
    identity = np.allclose(q, np.eye(3), atol=1e-12)
    return Normalization(q.T @ (center - t), radius, None if identity else q)


def write_svox2(scene: SceneFile, path) -> np.ndarray:
    """Write ``scene`` as a svox2 grid file that ``svox2.SparseGrid.load``
    reads; returns the 4x4 rigid ``world_to_svox2`` that carries the scene's
    cameras into the file's frame (also stored under :data:`WORLD_KEY`)."""
    a, world_to_svox2 = svox2_from_scene(scene)
    r = a.resolution
    links = np.full(r**3, -1, np.int32)
    links[a.voxel_index] = np.arange(len(a.voxel_index), dtype=np.int32)
    data = {
        "radius": a.frame.radii.astype(np.float32),
        "center": np.zeros(3, np.float32),
        "links": links.reshape(r, r, r),
        "density_data": a.density[:, None],
        "sh_data": a.sh.astype(np.float16),
        "basis_type": np.array(BASIS_SH),
        WORLD_KEY: world_to_svox2,
    }
    if a.background_data is not None:
        data.update(
            background_links=a.background_links,
            background_data=a.background_data,
            background_brightness=np.array(a.brightness, np.float32),
        )
    with atomic_file(path) as f:
        np.savez(f, **data)
    return world_to_svox2


# --- the background model ---------------------------------------------------------------


def _layer_density_scale(nlayers: int, radius: float) -> np.ndarray:
    """Per layer: ours = svox2 x scale. svox2's optical depth is
    ``radius sigma dt`` over the ray's length ``dt`` between shells; ours is
    ``sigma (1/r_prev - 1/r) BACKGROUND_DELTA``. For a ray from the centre
    ``dt = r - r_prev``, so the two agree for ``scale = radius r r_prev /
    BACKGROUND_DELTA``, taken at the radius where the layer's coordinate
    ``(1 - 1/r) L - 0.5`` is the layer's index."""
    radii = sample_radii(nlayers).numpy()
    inv = 1.0 - (np.arange(nlayers) + 0.5) / nlayers  # 1/r at each layer
    r = 1.0 / np.clip(inv, 1e-6, None)
    i = np.clip(np.searchsorted(radii, r), 1, len(radii) - 1)
    return radius * r * radii[i - 1] / BACKGROUND_DELTA


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img`` (X, Y, C) read at fractional (x, y) with texel ``i``'s value at
    coordinate ``i`` (x wraps, y is clamped)."""
    nx, ny = img.shape[:2]
    x0 = np.floor(x).astype(int)
    y0 = np.clip(np.floor(y).astype(int), 0, ny - 2)
    fx, fy = (x - x0)[..., None], np.clip(y - y0, 0, 1)[..., None]
    x1, x0 = (x0 + 1) % nx, x0 % nx
    top = img[x0, y0] * (1 - fx) + img[x1, y0] * fx
    bottom = img[x0, y0 + 1] * (1 - fx) + img[x1, y0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def background_from_svox2(a: Svox2Arrays, path: Path, fix: str) -> Background:
    """Our background model from svox2's (see the module docstring: its axes
    are turned onto ours, texels resampled half a texel, densities scaled)."""
    links, values = a.background_links, a.background_data
    if (
        links is None
        or links.ndim != 2
        or links.shape[0] != 2 * links.shape[1]
        or values.ndim != 3
        or values.shape[2] != 4
    ):
        raise InputError(path, "its background links and data are not a multi-sphere image", fix)
    w, h = links.shape
    nl = values.shape[1]
    if nl < 2 or h < 2:
        raise InputError(path, f"its background has {nl} layers of {h} rows; a model needs 2 or more of each", fix)
    ok = links >= 0
    if ok.any() and links[ok].max() >= len(values):
        raise InputError(path, "its background links point past its background data", fix)
    dense = np.zeros((w, h, nl, 4), np.float32)
    dense[ok] = values[links[ok]]
    rows, cols = np.meshgrid(np.arange(h), np.arange(2 * h), indexing="ij")
    texels = _bilinear(dense.reshape(w, h, nl * 4), cols + 0.5, rows + 0.5).reshape(h, 2 * h, nl, 4)
    color = torch.from_numpy(np.ascontiguousarray(texels[..., :3].transpose(2, 0, 1, 3)))
    scale = _layer_density_scale(nl, a.frame.radius).astype(np.float32)
    density = torch.from_numpy(np.ascontiguousarray(texels[..., 3].transpose(2, 0, 1)) * scale[:, None, None])
    return Background(color, density, torch.ones_like(density, dtype=torch.bool), float(a.brightness))


def background_to_svox2(bg: Background, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """svox2's ``background_links`` (2H, H) and ``background_data`` (2H H, L, 4) of our model."""
    h, nl = bg.height, bg.nlayers
    color = bg.color.detach().cpu().numpy()  # (L, H, 2H, 3)
    density = bg.density.detach().cpu().numpy() / _layer_density_scale(nl, radius)[:, None, None]
    ours = np.concatenate([color, density[..., None]], -1).transpose(2, 1, 0, 3)  # (2H, H, L, 4): svox2's axes
    # svox2's texel (i, j) sits at our coordinate (i - 0.5, j - 0.5): read ours there
    xs, ys = np.meshgrid(np.arange(2 * h) - 0.5, np.arange(h) - 0.5, indexing="ij")
    flat = _bilinear(ours.reshape(2 * h, h, nl * 4), xs, ys).reshape(2 * h * h, nl, 4)
    return np.arange(2 * h * h, dtype=np.int32).reshape(2 * h, h), flat.astype(np.float32)
