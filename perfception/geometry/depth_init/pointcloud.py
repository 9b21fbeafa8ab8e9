"""Coloured point clouds in world coordinates, and RGB-D unprojection."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..frame import Frame
from ..ply import write_ply


@dataclass(frozen=True)
class PointCloud:
    """``positions`` (N, 3) float64 world coordinates (metres) and ``colors`` (N, 3) uint8 RGB."""

    positions: np.ndarray
    colors: np.ndarray

    def __len__(self) -> int:
        return len(self.positions)

    @staticmethod
    def empty() -> PointCloud:
        return PointCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))

    @staticmethod
    def concatenate(clouds: Sequence[PointCloud]) -> PointCloud:
        if not clouds:
            return PointCloud.empty()
        return PointCloud(np.concatenate([c.positions for c in clouds]), np.concatenate([c.colors for c in clouds]))

    def select(self, mask_or_index) -> PointCloud:
        return PointCloud(self.positions[mask_or_index], self.colors[mask_or_index])

    def to_open3d(self) -> o3d.geometry.PointCloud:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.positions))
        pc.colors = o3d.utility.Vector3dVector(self.colors.astype(np.float64) / 255.0)
        return pc


def unproject_frame(
    frame: Frame, max_depth: float, budget: int, rng: np.random.Generator, min_depth: float = 0.0
) -> PointCloud:
    """World points of a frame's valid depth, at most ``budget`` of them.

    Depth outside ``(min_depth, max_depth]`` metres is ignored. Open3D
    unprojects on a pixel stride chosen so that about 1.3 x budget points
    come out (cheap), then ``budget`` of those are drawn at random. Cameras
    with lens distortion are unprojected exactly by :meth:`Camera.unproject`
    instead (Open3D's pinhole model has no distortion).
    """
    depth = frame.depth
    if depth is None:
        return PointCloud.empty()
    if min_depth > 0:
        depth = np.where(depth > min_depth, depth, 0.0).astype(np.float32)
    valid = int(np.count_nonzero((depth > 0) & (depth <= max_depth)))
    if valid == 0:
        return PointCloud.empty()
    stride = max(1, int(np.sqrt(valid / (1.3 * budget)))) if budget > 0 else 1
    cam = frame.camera
    if cam.distortion is None:
        rgbd = o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(frame.color))),
            o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth))),
        )
        pcd = o3d.t.geometry.PointCloud.create_from_rgbd_image(
            rgbd,
            o3d.core.Tensor(cam.K),
            o3d.core.Tensor(cam.w2c),
            depth_scale=1.0,
            depth_max=float(max_depth),
            stride=stride,
        )
        pos32 = pcd.point.positions.numpy()
        col = (
            np.clip(np.round(pcd.point.colors.numpy() * 255.0), 0, 255).astype(np.uint8)
            if "colors" in pcd.point
            else np.zeros((len(pos32), 3), np.uint8)
        )
        # Open3D's threads emit points in a varying order; sort (by the bits of
        # x and y, unique per point in practice) so the sample below is reproducible.
        bits = pos32.view(np.uint32).astype(np.uint64)
        order = np.argsort((bits[:, 0] << np.uint64(32)) | bits[:, 1], kind="stable")
        pos, col = pos32[order].astype(np.float64), col[order]
    else:
        d = np.where(depth <= max_depth, depth, 0.0)
        pos, idx = cam.unproject(d, stride=stride)
        col = frame.color.reshape(-1, 3)[idx]
    if budget > 0 and len(pos) > budget:
        keep = rng.choice(len(pos), budget, replace=False)
        pos, col = pos[keep], col[keep]
    return PointCloud(pos, col)


def write_point_cloud(path, cloud: PointCloud) -> None:
    """Write a binary PLY with colours (empty clouds too), atomically."""
    write_ply(path, cloud.positions, cloud.colors)
