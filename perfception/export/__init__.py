"""Inspection exports that need no display: points and meshes (PLY, GLB),
background layers, headless Open3D views, turntable videos and an HTML
report per scene or dataset."""

from .geometry import VoxelPoints, extract_mesh, voxel_points
from .job import WHAT, ExportConfig, ExportResult, export_dataset, export_scene

__all__ = [
    "WHAT",
    "ExportConfig",
    "ExportResult",
    "VoxelPoints",
    "export_dataset",
    "export_scene",
    "extract_mesh",
    "voxel_points",
]
