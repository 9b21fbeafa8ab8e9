"""The RGB-D initialisation stage (PeRFception's ScanNet init): depth maps
-> outlier-free points -> the initial occupancy grid of the fitter.

Files, in the stage's order: ``blur`` (sharp-frame filter), ``pointcloud``
(Open3D unprojection), ``voxels`` (5 cm voxels and their connected
components), ``tsdf`` (the Open3D VoxelBlockGrid cross-check) and
``stage`` (:func:`run_init`, its config and output folder). The frame it
writes the grid in and the grid itself are core types of the package,
:mod:`perfception.geometry.normalization` and
:mod:`perfception.geometry.occupancy`.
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
