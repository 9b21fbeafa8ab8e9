"""The RGB-D initialisation stage (PeRFception's ScanNet init): depth maps
-> outlier-free points -> the initial occupancy grid of the fitter.

Files, in the stage's order: ``blur`` (sharp-frame filter), ``pointcloud``
(Open3D unprojection), ``voxels`` (5 cm voxels and their connected
components), ``normalization`` (world <-> unit cube), ``occupancy`` (the
grid the fitter starts from), ``tsdf`` (the Open3D VoxelBlockGrid
cross-check) and ``stage`` (:func:`run_init`, its config and output folder).
"""

from .stage import (
    InitConfig,
    InitResult,
    OutlierFilter,
    config_to_json,
    occupancy_from_points,
    remove_outliers,
    run_init,
    write_defective,
    write_outputs,
)

__all__ = [
    "InitConfig",
    "InitResult",
    "OutlierFilter",
    "config_to_json",
    "occupancy_from_points",
    "remove_outliers",
    "run_init",
    "write_defective",
    "write_outputs",
]
