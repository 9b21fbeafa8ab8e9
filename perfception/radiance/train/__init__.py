"""Fitting: the image cache and split, the fused training step, TV and
RMSProp, camera alignment, the :class:`Fitter` (its step, events and
state) and a fit as a resumable run folder (:func:`run_fit`)."""

from __future__ import annotations

from ...exports import lazy_exports

#: public name -> the module of this package that defines it
_WHERE = {
    "ViewSet": "views",
    "RaySampler": "views",
    "split_indices": "views",
    "TrainStep": "step",
    "StepResult": "step",
    "composite_step": "step",
    "BackgroundStep": "background_step",
    "RMSProp": "optim",
    "tv_loss": "losses",
    "align_camera": "camera_alignment",
    "align_cameras": "camera_alignment",
    "Fitter": "fitter",
    "FitResult": "fit_job",
    "run_fit": "fit_job",
    "completed_fit": "fit_job",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _WHERE)
