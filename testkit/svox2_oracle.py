"""svox2 itself (``../shared/reference/svox2-ee80e2c``, BSD-2), imported as
the oracle of the conversions: its pure-PyTorch CPU renderer at its own
cameras (OpenCV axes, pixel centres at +0.5, half-voxel steps), and the
small grids and scenes the conversions are checked on."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from perfception.geometry.camera import Camera
from perfception.geometry.conventions import look_at
from perfception.geometry.normalization import Normalization
from perfception.radiance.formats.scene_file import SceneFile
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
from perfception.radiance.render.background import Background
from testkit.data_paths import SVOX2_REFERENCE


def import_svox2():
    if not (SVOX2_REFERENCE / "svox2" / "__init__.py").is_file():
        pytest.skip(f"svox2's reference package is not at {SVOX2_REFERENCE} (set PERFCEPTION_SVOX2)")
    if str(SVOX2_REFERENCE) not in sys.path:
        sys.path.insert(0, str(SVOX2_REFERENCE))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "CUDA extension svox2.csrc could not be loaded"
        import svox2
    return svox2


def svox2_render(grid, c2w: np.ndarray, f: float, w: int, h: int, brightness: float) -> np.ndarray:
    """(h, w, 3) float image of a svox2 grid at an OpenCV camera-to-world
    pose in svox2's world (principal point at the image centre)."""
    svox2 = import_svox2()
    grid.opt.background_brightness = brightness
    cam = svox2.Camera(torch.tensor(c2w, dtype=torch.float32), f, f, w / 2, h / 2, w, h)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rays = cam.gen_rays()
        n = len(rays.origins)
        out = torch.cat([grid.volume_render(rays[i : i + 4096], use_kernel=False) for i in range(0, n, 4096)])
    return out.clamp(0, 1).reshape(h, w, 3).numpy()


#: the side (pixels) and focal length of the oracle's views
VIEW = 24
FOCAL = 28.0


def camera(eye, target) -> tuple[Camera, np.ndarray]:
    """Our camera and its OpenCV camera-to-world (pixel centres: ours at
    integers, svox2's at +0.5, so the principal point is VIEW/2 - 0.5 here)."""
    c2w = look_at(np.asarray(eye, np.float64), np.asarray(target, np.float64))
    return Camera(VIEW, VIEW, FOCAL, FOCAL, VIEW / 2 - 0.5, VIEW / 2 - 0.5, c2w), c2w


def blob(r: int, center) -> tuple[np.ndarray, np.ndarray]:
    """Voxel coordinates and densities of a soft ball (peak 60 per unit length)."""
    c = np.stack(np.meshgrid(*[np.arange(r)] * 3, indexing="ij"), -1).reshape(-1, 3)
    u = (c + 0.5) / r * 2 - 1
    d = np.clip(60 * (0.7 - np.linalg.norm(u - center, axis=1)), 0, None)
    return c, d


def fill(g, r: int, seed: int):
    """A svox2 grid holding the soft ball and random SH."""
    c, d = blob(r, np.zeros(3))
    links = g.links[c[:, 0], c[:, 1], c[:, 2]].long()
    torch.manual_seed(seed)
    g.density_data.data[links] = torch.tensor(d, dtype=torch.float32)[:, None]
    g.sh_data.data[:] = torch.randn_like(g.sh_data) * 0.3
    return g


#: a per-axis radius (svox2's box): every axis's voxel a different length
BOX_RADIUS = [1.3, 0.7, 1.0]


def svox2_grid(svox2, basis_dim: int, r: int = 16, radius=1.3):
    """A svox2 grid off the origin holding the soft ball, SH of ``basis_dim``
    (``radius``: one number, or one per axis as :data:`BOX_RADIUS`)."""
    g = svox2.SparseGrid(reso=r, radius=radius, center=[0.2, -0.1, 0.05], basis_dim=basis_dim, device="cpu")
    return fill(g, r, 0)


def svox2_background_grid(svox2, density: float = 1.0):
    """A svox2 grid with an 8-layer MSI of a smooth colour ramp plus noise at ``density``."""
    g = svox2.SparseGrid(
        reso=16, radius=1.0, center=[0.0, 0.0, 0.0], basis_dim=9, background_nlayers=8, background_reso=8, device="cpu"
    )
    fill(g, 16, 2)
    smooth = torch.linspace(-0.6, 0.6, g.background_data.shape[0])[:, None, None]
    g.background_data.data[..., :3] = smooth + 0.1 * torch.randn_like(g.background_data[..., :3])
    g.background_data.data[..., 3] = density
    return g


def our_scene(with_background: bool, box: bool = False) -> SceneFile:
    """Our scene of the soft ball in a turned, shifted cube (or ``box``, of
    half extents 1.7, 0.9 and 1.2) and an 8-layer background."""
    r = 16
    rot = Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix()
    center = np.array([0.3, 0.1, -0.2])
    norm = Normalization.box(center, [1.7, 0.9, 1.2], rot) if box else Normalization(center, 1.7, rot)
    c, d = blob(r, np.array([0.1, 0.0, 0.0]))
    keep = d > 0
    torch.manual_seed(1)
    sh = torch.randn(int(keep.sum()), 27) * 0.3
    grid = PlenoxelGrid.from_coords(r, c[keep], norm, dens=torch.tensor(d[keep] * 1.3, dtype=torch.float32), sh=sh)
    if not with_background:
        return SceneFile(grid, {"type": "constant", "color": [1.0, 1.0, 1.0]})
    bg = Background.empty(8, 8, 0.0, 0.5)
    bg.color[:] = torch.randn(8, 8, 16, 3) * 0.1 + torch.linspace(-1, 1, 16)[None, None, :, None]
    bg.density[:] = 2.0
    return SceneFile(grid, {"type": "msi", "layers": 8, "rows": 8, "brightness": 0.5}, background_model=bg)
