"""The similarity transform from world coordinates into the Plenoxel cube.

``unit = (world - center) / radius`` maps the scene into the cube
[-1, 1]^3 (the "unit cube" of svox2, which calls this pair center/radius);
its inverse is ``world = unit * radius + center``. A grid of resolution R
puts voxel centres at integer grid coordinates
``grid = (unit + 1) * R / 2 - 0.5``, so voxel (0, 0, 0) is centred half a
voxel inside the cube's corner and one voxel is ``2 * radius / R`` metres.

A box (svox2's ``SparseGrid(radius=[rx, ry, rz])``) keeps ``unit`` and the
density's length unit isotropic, with ``radius`` its largest half extent, and
stretches only the grid: ``grid_i = (unit_i / aspect_i + 1) * R / 2 - 0.5``
with ``aspect = (rx, ry, rz) / radius`` (each at most 1, the largest 1). The
world -> grid map is then affine, not a similarity; :func:`grid_axes` reads
the rotation and per-axis scale back from it.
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
    #: (3,) half extents of a box over ``radius`` (None: the cube)
    aspect: np.ndarray | None = None

    def __post_init__(self):
        if self.aspect is not None:
            a = np.asarray(self.aspect, np.float64).reshape(-1)
            if a.shape != (3,) or not np.all(np.isfinite(a)) or a.min() <= 0 or abs(a.max() - 1.0) > 1e-9:
                raise ValueError(f"aspect must be 3 positive ratios whose largest is 1, got {a.tolist()}")
            object.__setattr__(self, "aspect", None if np.allclose(a, 1.0, rtol=0, atol=1e-12) else a)

    @staticmethod
    def box(center, radii, rotation: np.ndarray | None = None) -> Normalization:
        """The box with half extents ``radii`` (3,) along the (turned) axes, in world units."""
        r = np.asarray(radii, np.float64).reshape(-1)
        if r.shape != (3,) or not np.all(np.isfinite(r)) or r.min() <= 0:
            raise ValueError(f"a box needs 3 positive half extents, got {r.tolist()}")
        top = float(r.max())
        return Normalization(np.asarray(center, np.float64), top, rotation, r / top)

    @property
    def radii(self) -> np.ndarray:
        """(3,) world half extents along the cube's (turned) axes."""
        return self.radius * (np.ones(3) if self.aspect is None else np.asarray(self.aspect, np.float64))

    @property
    def is_cube(self) -> bool:
        return self.aspect is None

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
        """4x4: world point -> grid coordinate (voxel centres at integers);
        a similarity for a cube, affine for a box."""
        a = np.eye(4)
        a[:3, :3] = np.diag(resolution / 2.0 / self.radii * self.radius)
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
        """World length of one grid voxel (of a box: along its longest axis)."""
        return 2.0 * self.radius / resolution

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points) - self.center) @ self._r.T / self.radius

    def to_world(self, unit: np.ndarray) -> np.ndarray:
        return np.asarray(unit) * self.radius @ self._r + self.center

    def to_json(self) -> dict:
        d = {"center": np.asarray(self.center, np.float64).tolist(), "radius": float(self.radius)}
        if self.rotation is not None:
            d["rotation"] = np.asarray(self.rotation, np.float64).tolist()
        if self.aspect is not None:
            d["aspect"] = np.asarray(self.aspect, np.float64).tolist()
        return d

    @staticmethod
    def from_json(d: dict) -> Normalization:
        rot, aspect = d.get("rotation"), d.get("aspect")
        return Normalization(
            np.asarray(d["center"], np.float64),
            float(d["radius"]),
            None if rot is None else np.asarray(rot),
            None if aspect is None else np.asarray(aspect, np.float64),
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

    def with_grid(self, world_to_grid: np.ndarray, resolution: int) -> Normalization:
        """This cube stretched to the box that ``world_to_grid`` (4x4, as
        :meth:`world_to_grid` writes it) maps onto the R^3 grid."""
        a = np.asarray(world_to_grid, np.float64) @ np.linalg.inv(self.world_to_unit)
        scale = np.diag(a[:3, :3])
        if not np.allclose(a[:3, :3], np.diag(scale), rtol=0, atol=1e-6 * np.abs(scale).max()) or scale.min() <= 0:
            raise ValueError("world_to_grid is not world_to_unit followed by a per-axis scale")
        return Normalization(self.center, self.radius, self.rotation, (resolution / 2.0) / scale)


def grid_axes(world_to_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rotation (3, 3), scale (3,))`` with ``world_to_grid[:3, :3] =
    diag(scale) @ rotation``: each row of the matrix is a turned unit axis
    times its grid voxels per world unit (equal for a cube)."""
    m = np.asarray(world_to_grid, np.float64)[:3, :3]
    scale = np.linalg.norm(m, axis=1)
    return m / scale[:, None], scale
