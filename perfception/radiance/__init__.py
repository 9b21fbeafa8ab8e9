"""Plenoxel radiance fields on a plain CPU (and CUDA): fit them to posed
images, store them as self-contained scene files, render and score them.

The package is in stages, each a subpackage that imports only those
before it (see DESIGN.md): :mod:`.grid`, :mod:`.render`, :mod:`.formats`,
:mod:`.evaluate`, :mod:`.train`; :mod:`.config` (every option of a fit), :mod:`.presets` and
:mod:`._kernel` (the compiled kernel) are shared by all. The names below
are their entry points, each imported on first use."""

from __future__ import annotations

from ..exports import lazy_exports

#: public name -> the module of this package that defines it
_WHERE = {
    "Background": "render.background",
    "BackgroundConfig": "config",
    "BackgroundStep": "train.background_step",
    "FitConfig": "config",
    "FitResult": "train.fit_job",
    "Fitter": "train.fitter",
    "ForeignScene": "formats.foreign",
    "GridRays": "render.rays",
    "LRSchedule": "config",
    "PRESETS": "presets",
    "PlenoxelGrid": "grid.plenoxel_grid",
    "RMSProp": "train.optim",
    "RayBatch": "render.rays",
    "RaySampler": "train.views",
    "RenderConfig": "evaluate.render_job",
    "RenderOutput": "render.torch_renderer",
    "RenderedImage": "evaluate.metrics",
    "SceneFile": "formats.scene_file",
    "StepResult": "train.step",
    "TrainStep": "train.step",
    "ViewSet": "train.views",
    "align_camera": "train.camera_alignment",
    "align_cameras": "train.camera_alignment",
    "background_transmittance": "render.transmittance",
    "beta_loss": "render.transmittance",
    "camera_rays": "render.rays",
    "check_fit_memory": "grid.memory",
    "check_image_memory": "grid.memory",
    "completed_fit": "train.fit_job",
    "composite_step": "train.step",
    "default_lpips": "evaluate.lpips",
    "detect_kind": "formats.foreign",
    "error_strip": "evaluate.metrics",
    "evaluate_views": "evaluate.metrics",
    "grid_bytes": "grid.memory",
    "initial_grid": "grid.initialization",
    "load_lpips": "evaluate.lpips",
    "load_scene": "formats.scene_file",
    "look_at_point": "grid.initialization",
    "object_normalization": "grid.initialization",
    "preset": "presets",
    "psnr": "evaluate.metrics",
    "read_foreign": "formats.foreign",
    "read_perfception_checkpoint": "formats.perfception_release",
    "read_svox2": "formats.svox2",
    "render_background": "render.background",
    "render_camera": "evaluate.metrics",
    "render_cameras": "evaluate.render_job",
    "render_chunked": "render.torch_renderer",
    "render_rays": "render.torch_renderer",
    "render_rays_reference": "render.reference",
    "Backend": "render.backend",
    "rgb_to_sh_dc": "grid.sh",
    "rotate_sh": "grid.sh",
    "run_fit": "train.fit_job",
    "save_scene": "formats.scene_file",
    "sh_basis": "grid.sh",
    "sh_rotation": "grid.sh",
    "split_indices": "train.views",
    "ssim": "evaluate.metrics",
    "to_grid_space": "render.rays",
    "tv_loss": "train.losses",
    "with_overrides": "presets",
    "write_perfception_checkpoint": "formats.perfception_release",
    "write_scene_folder": "formats.foreign",
    "write_svox2": "formats.svox2",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _WHERE)
