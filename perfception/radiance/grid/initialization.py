"""Where a fit starts: the scene cube and the initial voxels.

* From an init grid (``grid.npz`` of ``apps/init_from_depth.py``): its
  normalisation and occupied voxels, density 0.1 (PeRFception ScanNet).
* Dense, for inward-looking captures (objects): the cube is centred on the
  point nearest to every camera's optical axis, with the half-size the
  object can have and still fit in the narrowest view
  (``median distance * tan(fov / 2)``), turned so that the cameras' mean up
  is +z, and every voxel starts at density 0.1.

  The reference (``similarity_from_cameras``) instead centres on the median
  of the axis points nearest the world origin and scales the median camera
  distance to 1, which puts the cameras inside the cube (hence its near
  clip of 0.35) and spends voxels on the space around them; the look-at
  point does not depend on where the capture's world origin happens to be,
  and the view-sized cube keeps the cameras outside it, leaving what lies
  beyond to the background model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ...errors import InputError
from ...geometry.camera import Camera
from ...geometry.normalization import Normalization
from ...geometry.occupancy import OccupancyGrid
from ...geometry.poses import up_rotation
from .plenoxel_grid import PlenoxelGrid


def look_at_point(cameras: Sequence[Camera]) -> tuple[np.ndarray, float]:
    """Least-squares point closest to all optical axes, and the share of
    cameras that have it in front of them."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras:
        d = c.forward
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.center
    p = np.linalg.lstsq(A, b, rcond=None)[0]
    front = np.mean([np.dot(p - c.center, c.forward) > 0 for c in cameras])
    return p, float(front)


def object_normalization(cameras: Sequence[Camera], margin: float = 1.05) -> Normalization:
    """The cube around the object inward-looking cameras look at (see the module docstring)."""
    centre, front = look_at_point(cameras)
    if front < 0.9:
        raise InputError(
            None,
            f"only {front * 100:.0f}% of the cameras look towards a common point, so no object cube can be placed",
            "for room-scale RGB-D scans run apps/init_from_depth.py and pass its grid.npz as ${init_grid}",
        )
    dist = np.median([np.linalg.norm(c.center - centre) for c in cameras])
    half_fov = min(min(math.atan(0.5 * c.width / c.fx), math.atan(0.5 * c.height / c.fy)) for c in cameras)
    return Normalization(centre, float(dist * math.tan(half_fov) * margin), up_rotation(cameras))


def initial_grid(
    cameras: Sequence[Camera],
    resolution: int,
    init: str,
    occupancy: OccupancyGrid | None,
    density: float = 0.1,
    margin: float = 1.05,
) -> PlenoxelGrid:
    """The starting grid for ``init`` = ``grid`` / ``dense`` / ``auto``."""
    mode = init
    if mode == "auto":
        mode = "grid" if occupancy is not None else "dense"
    if mode == "grid":
        if occupancy is None:
            raise InputError(
                None,
                "init 'grid' needs an occupancy grid",
                "give ${init_grid} DIR/grid.npz from apps/init_from_depth.py",
            )
        return PlenoxelGrid.from_occupancy(occupancy, density, resolution)
    if mode == "dense":
        return PlenoxelGrid.dense(resolution, object_normalization(cameras, margin), density)
    raise InputError(None, f"unknown init {init!r}", "use grid, dense or auto")
