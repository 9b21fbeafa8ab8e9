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
    """``center`` (3,) world point mapped to 0; ``radius`` world distance
    mapped to 1; ``rotation`` (3, 3), when given, turns the centred world
    into the cube's axes (``unit = rotation @ (world - center) / radius``;
    object scenes use it to put the cameras' mean up along +z)."""

    center: np.ndarray
    radius: float
    rotation: np.ndarray | None = None

    @staticmethod
    def fit(points: np.ndarray, margin: float = 0.05) -> Normalization:
        """The cube around a point set's bounding box, enlarged by ``margin``
        (a fraction of its half size) so that no point sits on the border."""
        lo, hi = points.min(0), points.max(0)
        center = 0.5 * (lo + hi)
        radius = 0.5 * float((hi - lo).max()) * (1.0 + margin)
        return Normalization(center, max(radius, 1e-6))

    @property
    def _r(self) -> np.ndarray:
        return np.eye(3) if self.rotation is None else np.asarray(self.rotation, np.float64)

    @property
    def world_to_unit(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self._r / self.radius
        m[:3, 3] = -(self._r @ np.asarray(self.center, np.float64)) / self.radius
        return m

    @property
    def unit_to_world(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self._r.T * self.radius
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
        return (np.asarray(points) - self.center) @ self._r.T / self.radius

    def to_world(self, unit: np.ndarray) -> np.ndarray:
        return np.asarray(unit) * self.radius @ self._r + self.center

    def to_json(self) -> dict:
        d = {"center": np.asarray(self.center, np.float64).tolist(), "radius": float(self.radius)}
        if self.rotation is not None:
            d["rotation"] = np.asarray(self.rotation, np.float64).tolist()
        return d

    @staticmethod
    def from_json(d: dict) -> Normalization:
        rot = d.get("rotation")
        return Normalization(
            np.asarray(d["center"], np.float64), float(d["radius"]), None if rot is None else np.asarray(rot)
        )

    @staticmethod
    def from_matrix(world_to_unit: np.ndarray) -> Normalization:
        m = np.asarray(world_to_unit, np.float64)
        scale = float(np.linalg.norm(m[:3, 0]))
        r = 1.0 / scale
        rot = m[:3, :3] * r
        center = -(rot.T @ m[:3, 3]) * r
        is_identity = np.allclose(rot, np.eye(3), atol=1e-12)
        return Normalization(center, float(r), None if is_identity else rot)
