"""The similarity transform from world coordinates into the Plenoxel cube.

``unit = (world - center) / radius`` maps the scene into the cube
[-1, 1]^3 (the "unit cube" of svox2, which calls this pair center/radius);
its inverse is ``world = unit * radius + center``. A grid of resolution R
puts voxel centres at integer grid coordinates
``grid = (unit + 1) * R / 2 - 0.5``, so voxel (0, 0, 0) is centred half a
voxel inside the cube's corner and one voxel is ``2 * radius / R`` metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Normalization:
    """``center`` (3,) world point mapped to 0; ``radius`` world distance mapped to 1."""

    center: np.ndarray
    radius: float

    @staticmethod
    def fit(points: np.ndarray, margin: float = 0.05) -> Normalization:
        """The cube around a point set's bounding box, enlarged by ``margin``
        (a fraction of its half size) so that no point sits on the border."""
        lo, hi = points.min(0), points.max(0)
        center = 0.5 * (lo + hi)
        radius = 0.5 * float((hi - lo).max()) * (1.0 + margin)
        return Normalization(center, max(radius, 1e-6))

    @property
    def world_to_unit(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] /= self.radius
        m[:3, 3] = -np.asarray(self.center) / self.radius
        return m

    @property
    def unit_to_world(self) -> np.ndarray:
        m = np.eye(4) * self.radius
        m[3, 3] = 1.0
        m[:3, 3] = self.center
        return m

    def world_to_grid(self, resolution: int) -> np.ndarray:
        """4x4: world point -> grid coordinate (voxel centres at integers)."""
        a = np.eye(4) * (resolution / 2.0)
        a[3, 3] = 1.0
        a[:3, 3] = resolution / 2.0 - 0.5
        return a @ self.world_to_unit

    def grid_to_world(self, resolution: int) -> np.ndarray:
        return np.linalg.inv(self.world_to_grid(resolution))

    def grid_points_to_world(self, coords: np.ndarray, resolution: int) -> np.ndarray:
        """World positions (N, 3) of grid coordinates (N, 3) (voxel centres at integers)."""
        m = self.grid_to_world(resolution)
        return np.asarray(coords, np.float64) @ m[:3, :3].T + m[:3, 3]

    def voxel_size(self, resolution: int) -> float:
        """World length of one grid voxel."""
        return 2.0 * self.radius / resolution

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points) - self.center) / self.radius

    def to_world(self, unit: np.ndarray) -> np.ndarray:
        return np.asarray(unit) * self.radius + self.center

    @staticmethod
    def from_matrix(world_to_unit: np.ndarray) -> Normalization:
        r = 1.0 / world_to_unit[0, 0]
        return Normalization(-world_to_unit[:3, 3] * r, float(r))
