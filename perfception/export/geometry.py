"""What a fitted scene is, as geometry: voxel points with colour, density
and per-voxel integers (labels, predictions), and a surface at a density
level (marching cubes), all in the capture's world frame (metres for
metric captures; OpenCV camera-to-world cameras, as everywhere).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.classes import IGNORE_LABEL, palette_colors
from ..io import to_uint8
from ..radiance.grid.plenoxel_grid import PlenoxelGrid
from ..radiance.grid.sh import C0 as SH_C0


@dataclass(frozen=True)
class VoxelPoints:
    """A scene's voxels as points.

    Attributes:
        xyz: (N, 3) float64 voxel centres, world frame.
        rgb: (N, 3) uint8 colour of the view-independent (DC) SH term.
        density: (N,) float32 raw density.
        voxel_size: voxel edge, world units.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    density: np.ndarray
    voxel_size: float

    def __len__(self) -> int:
        return len(self.xyz)


def dc_rgb(sh: np.ndarray) -> np.ndarray:
    """(N, 27) channel-major SH -> (N, 3) uint8 colour of the DC term (``SH_C0 * c + 0.5``, clipped)."""
    return to_uint8(SH_C0 * sh[:, 0::9] + 0.5)


def voxel_points(grid: PlenoxelGrid, min_density: float = 0.0) -> VoxelPoints:
    """The voxels of ``grid`` with density at least ``min_density``."""
    density = grid.density.numpy().astype(np.float32)
    keep = density >= min_density
    coords = grid.coords.numpy()[keep]
    xyz = grid.normalization.grid_points_to_world(coords, grid.resolution)
    return VoxelPoints(
        xyz, dc_rgb(grid.sh.numpy()[keep]), density[keep], grid.normalization.voxel_size(grid.resolution)
    )


def label_colors(labels: np.ndarray) -> np.ndarray:
    """ScanNet-20 palette colours (N, 3) uint8 of train labels (255: ignored, grey)."""
    return palette_colors(np.asarray(labels, np.int64))


def error_colors(labels: np.ndarray, predictions: np.ndarray) -> np.ndarray:
    """Green where the prediction matches the label, red where not, grey where unlabelled."""
    out = np.full((len(labels), 3), 160, np.uint8)
    known = labels != IGNORE_LABEL
    out[known & (labels == predictions)] = (40, 170, 60)
    out[known & (labels != predictions)] = (220, 40, 40)
    return out


def align_predictions(points: VoxelPoints, centers: np.ndarray, labels: np.ndarray, voxel_size: float) -> np.ndarray:
    """Per-voxel predictions from a prediction file's own voxel centres
    (``segment.py predict`` may have dropped low-density voxels): the
    nearest centre within one voxel, else :data:`IGNORE_LABEL`."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(np.asarray(centers, np.float64)).query(points.xyz, distance_upper_bound=1.01 * voxel_size)
    out = np.full(len(points), IGNORE_LABEL, np.int64)
    hit = np.isfinite(d)
    out[hit] = np.asarray(labels)[i[hit]]
    return out


def density_volume(grid: PlenoxelGrid) -> np.ndarray:
    """(R, R, R) float32 density, 0 where the grid has no voxel."""
    r = grid.resolution
    vol = np.zeros((r, r, r), np.float32)
    c = grid.coords.numpy()
    vol[c[:, 0], c[:, 1], c[:, 2]] = np.maximum(grid.density.numpy(), 0)
    return vol


def extract_mesh(grid: PlenoxelGrid, level: float = 10.0):
    """The surface where density crosses ``level`` (marching cubes on the
    padded grid, so a closed field gives a closed mesh), vertex colours from
    the nearest voxel's DC term, in the world frame. An Open3D TriangleMesh."""
    import open3d as o3d
    from scipy.spatial import cKDTree
    from skimage.measure import marching_cubes

    vol = np.pad(density_volume(grid), 1)
    if vol.max() <= level:
        raise InputError(
            None,
            f"no voxel is denser than the mesh level {level:g} (the densest is {vol.max():.3g})",
            "lower ${mesh_level}",
        )
    verts, faces, _, _ = marching_cubes(vol, level=level)
    verts = verts - 1.0  # undo the padding: grid coordinates, voxel centres at integers
    xyz = grid.normalization.grid_points_to_world(verts, grid.resolution)
    coords = grid.coords.numpy()
    _, nearest = cKDTree(coords).query(verts)
    colors = dc_rgb(grid.sh.numpy()[nearest]).astype(np.float64) / 255
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(xyz), o3d.utility.Vector3iVector(faces[:, ::-1].copy()))
    mesh.vertex_colors = o3d.utility.Vector3dVector(colors)
    mesh.compute_vertex_normals()
    return mesh


def write_mesh(mesh, path: Path) -> None:
    """A TriangleMesh to PLY (Open3D) or GLB (trimesh), written to a
    temporary name and renamed. Open3D 0.20's own GLB writer produces files
    whose buffer views are out of range (neither it nor Assimp reads them
    back), so the binary glTF comes from trimesh."""
    import open3d as o3d

    from ..io import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".glb":
            import trimesh

            colors = to_uint8(np.asarray(mesh.vertex_colors))
            alpha = np.full((len(colors), 1), 255, np.uint8)
            tm = trimesh.Trimesh(
                np.asarray(mesh.vertices),
                np.asarray(mesh.triangles),
                vertex_colors=np.hstack([colors, alpha]),
                process=False,
            )
            tmp.write_bytes(tm.export(file_type="glb"))
            return
        tmp_named = tmp.with_name(tmp.name + path.suffix)  # Open3D picks the format by suffix
        if not o3d.io.write_triangle_mesh(str(tmp_named), mesh, write_vertex_colors=True):
            raise OSError(f"Open3D could not write {path}")
        tmp_named.replace(tmp)
