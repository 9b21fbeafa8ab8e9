"""One scene's fit, end to end: a pure function of the input folder, the
init grid and the config, writing one output folder.

Outputs in ``out``:

* ``scene.npz``: the fitted scene (see :mod:`.scene_file`), quantised, with
  the held-out cameras as recorded and, where scored, aligned and interpolated;
* ``metrics.json``: held-out PSNR/SSIM (per view and mean, of the saved,
  quantised scene), the PSNR lost to quantisation, train time, steps,
  voxels, file size, throughput (of the steps); with camera alignment its
  passes (``camera_alignment``), their time (``align_seconds``, part of
  ``train_seconds``), how smoothly the training cameras' corrections drift
  along the capture (``correction_drift``) and, with ``align.eval``, the held-out figures
  after aligning each test camera (``aligned_psnr_mean``, ``aligned_ssim_mean``,
  ``aligned_per_view``, ``test_alignment``) and, with ``align.interpolate``,
  those at poses interpolated from the training cameras' corrections
  (``interpolated_psnr_mean``, ``interpolated_ssim_mean``,
  ``interpolated_per_view``, ``test_interpolation``);
* ``config.json``: every option as resolved, with the input paths;
* ``renders/test_<name>.png``: render | ground truth | error strips;
* ``checkpoint.pt``: the resume point (removed when the fit completes,
  unless ``keep_checkpoint``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...geometry.occupancy import OccupancyGrid
from ...geometry.poses import object_frames
from ...geometry.scene import Scene, evenly_spaced
from ...io import make_folder, read_json, write_json_atomic
from ...run.job import RunFolder
from ..config import FitConfig, background_value
from ..evaluate.lpips import MIN_SIDE, default_lpips
from ..evaluate.metrics import evaluate_views
from ..formats.scene_file import SceneFile, quantized_background, quantized_grid, save_scene
from ..grid.initialization import initial_grid
from ..grid.memory import check_fit_memory, check_image_memory
from .camera_alignment import (
    align_cameras,
    corrections_between,
    drift_correlation,
    interpolated_cameras,
    motion_angle_deg,
    motion_rms,
    summarize,
)
from .fitter import Fitter
from .views import ViewSet, split_indices


@dataclass
class FitResult:
    """A finished fit: its scene file and metrics. ``fitter`` holds the
    optimisation state, or None when ``already_complete`` (a resume of a fit
    that had finished: nothing was run)."""

    scene_path: Path
    metrics: dict
    fitter: Fitter | None
    already_complete: bool = False


#: a fit's checkpoint format tag
CHECKPOINT_FORMAT = "perfception-checkpoint"
#: what a finished fit leaves beside ``config.json``
RESULTS = ("scene.npz", "metrics.json")


def fit_folder(out: Path, resume: bool = False, inputs=()) -> RunFolder:
    """The run folder of a fit in ``out`` (claimed; see :mod:`perfception.run.folder`)."""
    return RunFolder.open(out, "fit", CHECKPOINT_FORMAT, "fit", inputs, resume)


def completed_fit(out: Path, config: FitConfig) -> FitResult | None:
    """The fit already finished in ``out`` with ``config`` (no checkpoint left,
    scene file, metrics and options written), or None if there is none. A
    finished fit with other options is an error: resuming would not continue
    it, and starting over would overwrite it."""
    folder = RunFolder(Path(out), CHECKPOINT_FORMAT, "fit")
    if not folder.finished(config, RESULTS):
        return None
    try:
        metrics = read_json(
            folder.path / "metrics.json", "finished fit's metrics", "delete the output folder to fit again"
        )
    except (OSError, ValueError) as e:
        raise InputError(
            folder.path / "metrics.json",
            f"a finished fit's metrics cannot be read ({type(e).__name__})",
            "delete the output folder to fit again",
        ) from None
    return FitResult(folder.path / "scene.npz", metrics, None, already_complete=True)


def run_fit(
    scene: Scene,
    out: Path,
    config: FitConfig,
    *,
    init_grid: Path | None = None,
    resume: bool = False,
    show_progress: bool = True,
    keep_checkpoint: bool = False,
    lpips_fn="default",
    stop_after: int | None = None,
) -> FitResult | None:
    """Fit ``scene`` with ``config`` into ``out`` (see the module docstring).

    ``init_grid`` is a ``grid.npz`` from the depth-init stage. ``lpips_fn``
    scores the held-out views' LPIPS: ``"default"`` is LPIPS-VGG and -Alex
    (:func:`~perfception.radiance.evaluate.lpips.default_lpips`), None none. ``stop_after``
    ends the run (with a checkpoint) after that many steps, as a crash would;
    a later call with ``resume=True`` continues it. Returns None when stopped
    early. With ``resume`` a fit that already finished in ``out`` is not run
    again (see :func:`completed_fit`); without it a finished fit is refused,
    as is one of other options either way (:meth:`RunFolder.begin`).
    """
    folder = fit_folder(out, resume, (scene.root, init_grid))
    if folder.begin(config, RESULTS, resume, leftovers=("renders",)):
        return completed_fit(folder.path, config)
    train, test = _views(scene, config, show_progress)
    fitter = _fitter(config, train, init_grid)
    if test is not None and config.run.eval_every:
        fitter.probe = (test.cameras[0], test.target(0, _bg_value(config.background.eval_color)))
    if resume:
        folder.resume(fitter, config)
    until = config.steps if stop_after is None else min(config.steps, fitter.step + stop_after)
    fitter.run(until, folder, config.run.checkpointer(), show_progress)
    if fitter.step < config.steps:
        return None
    done = _evaluate(fitter, config, train, test, folder.path / "renders", lpips_fn)
    metrics, path = done.metrics, folder.path / "scene.npz"
    metrics["file_bytes"] = save_scene(path, _scene_file(fitter, config, test, done), config.grid.density_dtype)
    write_json_atomic(folder.path / "metrics.json", metrics)
    extra = {
        "scene": str(scene.root),
        "format": scene.format,
        "init_grid": str(init_grid) if init_grid else None,
        "backend_used": fitter.backend,
    }
    folder.finish(config, extra, keep_checkpoint)
    return FitResult(path, metrics, fitter)


def _views(scene: Scene, config: FitConfig, show_progress: bool) -> tuple[ViewSet, ViewSet | None]:
    """The training and held-out views (the object-capture filter when asked,
    at most ``max_frames``, then the holdout rule)."""
    if config.views.object_frames:
        scene = object_frames(scene)
    frames = evenly_spaced(len(scene), config.views.max_frames)
    splits = scene.metadata.get("splits")
    train_pos, test_pos = split_indices(
        len(frames), config.views.holdout, [splits[i] for i in frames] if splits else None
    )
    if not train_pos:
        raise InputError(
            scene.root, "no training frame left after holding out test views", "use fewer held-out views (${holdout})"
        )
    size = config.views.image_size or _longest_side(scene, config.views.max_image_side)
    check_image_memory(len(frames), size or scene.records[frames[0]].camera.size)
    train = ViewSet.from_scene(scene, [frames[i] for i in train_pos], size, show_progress, "training views")
    if not test_pos:
        return train, None
    return train, ViewSet.from_scene(scene, [frames[i] for i in test_pos], size, show_progress, "test views")


def _longest_side(scene: Scene, max_side: int | None) -> tuple[int, int] | None:
    """The first frame's size shrunk (aspect kept) so its longest side is at most ``max_side``."""
    if max_side is None or len(scene) == 0:
        return None
    return scene.records[0].camera.size_within(max_side)


def _fitter(config: FitConfig, train: ViewSet, init_grid: Path | None) -> Fitter:
    """The optimiser on its initial grid (its memory checked first)."""
    occupancy = OccupancyGrid.load(init_grid) if init_grid is not None else None
    check_fit_memory(config, train, occupancy)
    grid = initial_grid(
        train.cameras,
        config.grid.resolution,
        config.grid.init,
        occupancy,
        config.grid.init_density,
        config.grid.object_margin,
    )
    return Fitter(config, train, grid)


@dataclass
class _Evaluation:
    """The metrics of a finished fit, and the held-out cameras at the other
    evaluation poses (``aligned``, ``interpolated``) where they were scored."""

    metrics: dict
    refined_test_cameras: dict


def _evaluate(
    fitter: Fitter, config: FitConfig, train: ViewSet, test: ViewSet | None, renders: Path, lpips_fn
) -> _Evaluation:
    """Held-out metrics of the scene as it will be stored (quantised), the
    float grid's PSNR beside them, and the run's figures (``train`` holds the
    training views at their recorded poses)."""
    final = fitter.grid
    metrics: dict = {}
    refined: dict = {}
    lpips_note = None
    if test is not None and isinstance(lpips_fn, str):
        lpips_fn, lpips_note = default_lpips()
    if test is not None:
        targets = [test.target(i, _bg_value(config.background.eval_color)) for i in range(len(test))]
        make_folder(renders)
        model = fitter.background
        bg = config.background.eval_color if model is None else model
        float_metrics = evaluate_views(
            final,
            test.cameras,
            targets,
            test.names,
            background=bg,
            backend=fitter.backend,
            near_clip=config.views.near_clip,
        )
        stored = quantized_grid(final, config.grid.density_dtype)
        stored_bg = bg if model is None else quantized_background(model)
        metrics = evaluate_views(
            stored,
            test.cameras,
            targets,
            test.names,
            background=stored_bg,
            backend=fitter.backend,
            strips_dir=renders,
            lpips_fn=lpips_fn,
            masks=test.masks,
            near_clip=config.views.near_clip,
        )
        metrics["psnr_float_mean"] = float_metrics["psnr_mean"]
        metrics["quantization_loss_db"] = float_metrics["psnr_mean"] - metrics["psnr_mean"]
        if config.align.eval:
            # the grid is frozen; each camera's 6 pose parameters are fitted to its own photograph
            found = align_cameras(
                stored,
                test.cameras,
                targets,
                background=stored_bg,
                config=config.align,
                backend=fitter.backend,
                near_clip=config.views.near_clip,
            )
            refined["aligned"] = [a.camera for a in found]
            shifts = [a.correction for a in found]
            metrics.update(
                _scored_at(
                    stored, stored_bg, config, test, targets, refined["aligned"], shifts, "aligned", fitter.backend
                )
            )
            metrics["test_alignment"] = summarize(found)
        if config.align.interpolate:
            moved = interpolated_cameras(train.cameras, fitter.views.cameras, train.frames, test.cameras, test.frames)
            refined["interpolated"] = moved
            shifts = corrections_between(test.cameras, moved)
            metrics.update(
                _scored_at(stored, stored_bg, config, test, targets, moved, shifts, "interpolated", fitter.backend)
            )
            metrics["test_interpolation"] = {"cameras": len(moved), **motion_rms(shifts)}
    else:
        metrics.update(psnr_mean=None, ssim_mean=None, lpips_mean=None, per_view=[])
    if test is not None and (metrics.get("lpips_mean") is None or metrics.get("lpips_alex_mean") is None):
        metrics["lpips_note"] = lpips_note or (
            f"LPIPS not computed for views under {MIN_SIDE} px" if lpips_fn is not None else "LPIPS not asked for"
        )
    seconds = max(fitter.train_seconds - fitter.align_seconds, 1e-9)  # throughput of the steps alone
    metrics.update(
        train_seconds=fitter.train_seconds,
        steps=fitter.step,
        resumed_from=fitter.resumed_from,
        phase_seconds=fitter.phase_seconds,
        num_voxels=final.num_voxels,
        resolution=final.resolution,
        backend=fitter.backend,
        train_views=len(fitter.views),
        test_views=0 if test is None else len(test),
        samples_per_second=fitter.samples_in_box / seconds,
        occupied_samples_per_second=fitter.samples_used / seconds,
    )
    if config.align.steps:
        metrics["camera_alignment"] = fitter.alignments
        metrics["align_seconds"] = fitter.align_seconds
        metrics["correction_drift"] = drift_correlation(corrections_between(train.cameras, fitter.views.cameras))
    return _Evaluation(metrics, refined)


def _scored_at(
    grid,
    background,
    config: FitConfig,
    test: ViewSet,
    targets: list,
    cameras: list,
    shifts: list,
    prefix: str,
    backend: str,
) -> dict:
    """Held-out figures with the test views at ``cameras`` (each the recorded
    camera moved by its (4, 4) camera-frame motion in ``shifts``): the
    ``<prefix>_psnr_mean``, ``<prefix>_ssim_mean`` and ``<prefix>_per_view``
    (each view's figures with its shift's translation and rotation)."""
    got = evaluate_views(
        grid,
        cameras,
        targets,
        test.names,
        background=background,
        backend=backend,
        near_clip=config.views.near_clip,
    )
    per_view = [
        {**row, "translation": float(np.linalg.norm(m[:3, 3])), "rotation_deg": motion_angle_deg(m)}
        for row, m in zip(got["per_view"], shifts)
    ]
    return {
        f"{prefix}_psnr_mean": got["psnr_mean"],
        f"{prefix}_ssim_mean": got["ssim_mean"],
        f"{prefix}_per_view": per_view,
    }


def _scene_file(fitter: Fitter, config: FitConfig, test: ViewSet | None, done: _Evaluation) -> SceneFile:
    # the training cameras as fitted (aligned at align.steps), the test cameras as recorded and
    # at the other evaluation poses
    return SceneFile(
        grid=fitter.grid,
        background={"type": "constant", "color": [_bg_value(config.background.eval_color)] * 3},
        train_cameras=fitter.views.cameras,
        test_cameras=[] if test is None else test.cameras,
        train_names=fitter.views.names,
        test_names=[] if test is None else test.names,
        config=config.to_json(),
        metrics={k: v for k, v in done.metrics.items() if not k.endswith("per_view")},
        background_model=fitter.background,
        refined_test_cameras=done.refined_test_cameras,
    )


def _bg_value(name: str) -> float:
    return background_value(name, random_as=0.5)
