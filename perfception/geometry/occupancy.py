"""The initial occupancy grid that ``init_from_depth`` writes and the Plenoxel
fitter reads (``grid.npz``).

File format (``numpy.savez_compressed``), version 1:

================== ============ =================================================
key                dtype/shape  meaning
================== ============ =================================================
format             str          ``"perfception-occupancy"``
format_version     int          1
resolution         int          R: the grid is R^3 voxels over the cube [-1, 1]^3
indices            int16 (N, 3) occupied voxels (i, j, k) along x, y, z, 0..R-1
world_to_unit      f8 (4, 4)    similarity world -> [-1, 1]^3 (see normalization.py)
world_to_grid      f8 (4, 4)    world -> grid coordinates (voxel centres at integers)
voxel_size_m       f8           world size of one grid voxel (2 radius / R)
source_voxel_m     f8           the outlier-filter voxel size the points came through
dilation           int          how many 26-neighbour dilations were applied
================== ============ =================================================
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..io import read_npz, savez_atomic
from ..resources import require_memory
from .normalization import Normalization
from .voxel_index import grid_coords, linear_index

FORMAT = "perfception-occupancy"


def dilate_dense(occ: np.ndarray, steps: int) -> np.ndarray:
    """``steps`` 3x3x3 (26-neighbour) dilations of a 3D bool array.

    ``steps`` box dilations are one dilation by a (2 steps + 1)^3 box:
    ``scipy.ndimage.maximum_filter``, which runs it as three separable 1D
    passes (voxels beyond the border count as empty).
    """
    occ = np.asarray(occ, dtype=bool)
    if steps <= 0:
        return occ.copy()
    return ndimage.maximum_filter(occ, size=2 * int(steps) + 1, mode="constant", cval=False)


FORMAT_VERSION = 1


@dataclass(frozen=True)
class OccupancyGrid:
    """Occupied voxels of an R^3 grid over a normalised scene."""

    resolution: int
    indices: np.ndarray
    normalization: Normalization
    source_voxel_m: float = 0.05
    dilation: int = 0

    @property
    def world_to_grid(self) -> np.ndarray:
        return self.normalization.world_to_grid(self.resolution)

    @property
    def voxel_size_m(self) -> float:
        return self.normalization.voxel_size(self.resolution)

    def __len__(self) -> int:
        return len(self.indices)

    @staticmethod
    def from_points(
        points: np.ndarray, normalization: Normalization, resolution: int, source_voxel_m: float = 0.05
    ) -> OccupancyGrid:
        """The voxels that contain at least one of the world ``points``."""
        g = points @ normalization.world_to_grid(resolution)[:3, :3].T + normalization.world_to_grid(resolution)[:3, 3]
        idx = np.floor(g + 0.5).astype(np.int64)  # nearest voxel centre = containing voxel
        idx = idx[np.all((idx >= 0) & (idx < resolution), axis=1)]
        r = resolution
        idx = grid_coords(np.unique(linear_index(idx, r)), r)
        return OccupancyGrid(resolution, idx.astype(np.int16), normalization, source_voxel_m, 0)

    def dense(self) -> np.ndarray:
        """(R, R, R) bool occupancy."""
        d = np.zeros((self.resolution,) * 3, dtype=bool)
        i = self.indices.astype(np.int64)
        d[i[:, 0], i[:, 1], i[:, 2]] = True
        return d

    def dilated(self, steps: int) -> OccupancyGrid:
        """Grow the occupied set by ``steps`` 26-neighbour (3x3x3) dilations."""
        if steps <= 0:
            return self
        d = dilate_dense(self.dense(), steps)
        return replace(self, indices=np.argwhere(d).astype(np.int16), dilation=self.dilation + steps)

    def centers_world(self) -> np.ndarray:
        """World positions (N, 3) of the occupied voxel centres."""
        return self.normalization.grid_points_to_world(self.indices, self.resolution)

    def save(self, path) -> None:
        savez_atomic(
            path,
            format=np.array(FORMAT),
            format_version=np.array(FORMAT_VERSION),
            resolution=np.array(self.resolution),
            indices=self.indices.astype(np.int16),
            world_to_unit=self.normalization.world_to_unit,
            world_to_grid=self.world_to_grid,
            voxel_size_m=np.array(self.voxel_size_m),
            source_voxel_m=np.array(self.source_voxel_m),
            dilation=np.array(self.dilation),
        )

    @staticmethod
    def load(path) -> OccupancyGrid:
        path = Path(path)
        data = read_npz(
            path,
            "perfception occupancy grid",
            "pass the grid.npz written by apps/init_from_depth.py (run it again)",
            FORMAT,
            (FORMAT_VERSION,),
            ("resolution", "indices", "world_to_unit", "source_voxel_m", "dilation"),
        )
        res = int(data["resolution"])
        require_memory(res**3, f"a {res}^3 occupancy grid", path, "run apps/init_from_depth.py with a smaller grid")
        idx = data["indices"].astype(np.int64)
        if idx.ndim != 2 or idx.shape[1] != 3 or (len(idx) and (idx.min() < 0 or idx.max() >= res)):
            raise InputError(
                path, "its voxel indices are malformed or outside the grid", "re-run apps/init_from_depth.py"
            )
        norm = Normalization.from_matrix(data["world_to_unit"])
        return OccupancyGrid(res, idx.astype(np.int16), norm, float(data["source_voxel_m"]), int(data["dilation"]))
