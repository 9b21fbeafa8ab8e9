"""A TSDF reconstruction with Open3D's ``VoxelBlockGrid``, as an independent
check of the depth-initialised points."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from ...options import JsonConfig, nonnegative, positive
from ..frame import Frame


@dataclass(frozen=True)
class TsdfConfig(JsonConfig):
    """Attributes:
    voxel_size: TSDF voxel edge (m).
    trunc_voxels: truncation distance in voxels.
    block_resolution: voxels per block edge.
    block_count: initial hash capacity in blocks (it grows as needed;
        allocating a large one up front costs seconds).
    weight_threshold: minimum integration weight of extracted surface points.
    max_depth: depth beyond this (m) is not integrated.
    """

    voxel_size: float = positive(0.02)
    trunc_voxels: float = positive(4.0)
    block_resolution: int = positive(8)
    block_count: int = positive(5000)
    weight_threshold: float = nonnegative(2.0)
    max_depth: float = positive(6.0)


class TsdfIntegrator:
    """Integrates frames one at a time; times only the integration."""

    def __init__(self, config: TsdfConfig = TsdfConfig()):
        self.config = config
        self.seconds = 0.0
        self.frames = 0
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"),
            attr_dtypes=(o3d.core.float32, o3d.core.float32),
            attr_channels=((1), (1)),
            voxel_size=config.voxel_size,
            block_resolution=config.block_resolution,
            block_count=config.block_count,
            device=o3d.core.Device("CPU:0"),
        )

    def integrate(self, frame: Frame) -> None:
        if frame.depth is None or frame.camera.distortion is not None:
            return
        t = time.perf_counter()
        depth = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(frame.depth)))
        K = o3d.core.Tensor(frame.camera.K)
        E = o3d.core.Tensor(frame.camera.w2c)
        c = self.config
        blocks = self.vbg.compute_unique_block_coordinates(depth, K, E, 1.0, c.max_depth, c.trunc_voxels)
        self.vbg.integrate(blocks, depth, K, E, 1.0, c.max_depth, c.trunc_voxels)
        self.seconds += time.perf_counter() - t
        self.frames += 1

    def surface_points(self) -> np.ndarray:
        """(N, 3) world points on the TSDF zero crossing with enough weight."""
        pcd = self.vbg.extract_point_cloud(weight_threshold=self.config.weight_threshold)
        if "positions" not in pcd.point:
            return np.zeros((0, 3))
        return pcd.point.positions.numpy().astype(np.float64)


@dataclass(frozen=True)
class SurfaceAgreement:
    """How two point sets agree.

    Attributes:
        precision: share of ``points`` within ``threshold_m`` of the surface.
        recall: share of surface points within ``threshold_m`` of ``points``.
        chamfer_m: mean of the two mean nearest-neighbour distances (m).
        threshold_m: the distance used for precision and recall.
        points, surface_points: how many points each set had (after subsampling).
    """

    precision: float
    recall: float
    chamfer_m: float | None
    threshold_m: float
    points: int
    surface_points: int


def compare_points(
    points: np.ndarray, surface: np.ndarray, threshold: float = 0.05, max_points: int = 200_000, seed: int = 0
) -> SurfaceAgreement:
    """Precision, recall and Chamfer distance between two point sets
    (each subsampled to ``max_points`` for speed)."""
    rng = np.random.default_rng(seed)

    def sub(p):
        return p[rng.choice(len(p), max_points, replace=False)] if len(p) > max_points else p

    a, b = sub(points), sub(surface)
    if len(a) == 0 or len(b) == 0:
        return SurfaceAgreement(0.0, 0.0, None, threshold, len(a), len(b))  # no distance between empty sets
    d_ab, _ = cKDTree(b).query(a, workers=-1)
    d_ba, _ = cKDTree(a).query(b, workers=-1)
    return SurfaceAgreement(
        precision=float((d_ab <= threshold).mean()),
        recall=float((d_ba <= threshold).mean()),
        chamfer_m=float(0.5 * (d_ab.mean() + d_ba.mean())),
        threshold_m=threshold,
        points=len(a),
        surface_points=len(b),
    )
