"""The sparse Plenoxel grid: voxels (density + degree-2 SH) behind a link
table over R^3, its spherical harmonics, the grid a fit starts from and
what a grid costs in memory."""

from __future__ import annotations

from ...exports import lazy_exports

#: public name -> the module of this package that defines it
_WHERE = {
    "PlenoxelGrid": "plenoxel_grid",
    "initial_grid": "initialization",
    "object_normalization": "initialization",
    "look_at_point": "initialization",
    "sh_basis": "sh",
    "rgb_to_sh_dc": "sh",
    "rotate_sh": "sh",
    "sh_rotation": "sh",
    "grid_bytes": "memory",
    "check_fit_memory": "memory",
    "check_image_memory": "memory",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _WHERE)
