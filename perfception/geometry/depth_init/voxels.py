"""Voxel downsampling and connected components of occupied voxels (Open3D)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .pointcloud import PointCloud


@dataclass(frozen=True)
class VoxelCloud:
    """One point per occupied voxel.

    Attributes:
        points: the mean of each voxel's points (M, 3), with ``colors`` (M, 3) uint8.
        coords: integer voxel coordinates (M, 3): voxel ``c`` spans
            ``origin + c * voxel_size`` to ``origin + (c + 1) * voxel_size``.
        origin: (3,) world position of voxel (0, 0, 0)'s lower corner.
        voxel_size: edge length in metres.
    """

    points: PointCloud
    coords: np.ndarray
    origin: np.ndarray
    voxel_size: float

    def __len__(self) -> int:
        return len(self.coords)

    def index_of(self, positions: np.ndarray) -> np.ndarray:
        """Integer voxel coordinates of world positions (N, 3)."""
        return np.floor((positions - self.origin) / self.voxel_size).astype(np.int64)


def voxel_downsample(cloud: PointCloud, voxel_size: float) -> VoxelCloud:
    """Average points and colours per voxel with Open3D's ``voxel_down_sample``.

    Open3D puts the grid's corner half a voxel below the cloud's minimum; the
    mean of a voxel's points lies inside that voxel, so each output point
    names its voxel.
    """
    if len(cloud) == 0:
        return VoxelCloud(PointCloud.empty(), np.zeros((0, 3), np.int64), np.zeros(3), voxel_size)
    pc = cloud.to_open3d()
    origin = np.asarray(pc.get_min_bound()) - voxel_size * 0.5
    down = pc.voxel_down_sample(voxel_size)
    pos = np.asarray(down.points)
    col = np.clip(np.round(np.asarray(down.colors) * 255.0), 0, 255).astype(np.uint8)
    coords = np.floor((pos - origin) / voxel_size).astype(np.int64)
    # Means that round onto a voxel face (float error) would name two voxels as one.
    uniq, first = np.unique(coords, axis=0, return_index=True)
    if len(uniq) != len(coords):
        first = np.sort(first)
        pos, col, coords = pos[first], col[first], coords[first]
    return VoxelCloud(PointCloud(pos, col), coords, origin, float(voxel_size))


def connected_components(coords: np.ndarray) -> np.ndarray:
    """26-connected components of occupied voxels, by Open3D's DBSCAN.

    On integer coordinates, the 26 neighbours of a voxel lie within sqrt(3)
    and the next voxels out at 2, so DBSCAN with eps = 1.9 and one point per
    core is exactly 26-connectivity.

    Returns:
        (M,) int64 component ids, renumbered so that 0 is the largest
        component, 1 the next, and so on (ties by first voxel).
    """
    if len(coords) == 0:
        return np.zeros(0, np.int64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(coords, dtype=np.float64)))
    raw = np.asarray(pc.cluster_dbscan(eps=1.9, min_points=1, print_progress=False), dtype=np.int64)
    sizes = np.bincount(raw)
    order = np.lexsort((np.arange(len(sizes)), -sizes))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[raw]
