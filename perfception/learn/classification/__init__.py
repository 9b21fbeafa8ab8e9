"""Scene classification on object datasets (PeRFception-CO3D's tasks): 3D
on the Plenoxel voxels with sparse ResNets, 2D on random-pose renders with
background augmentation."""

from .data import (
    ClassificationSet,
    SampleEntry,
    lazy_samples,
    load_samples,
    open_classification,
    photo_views,
    read_sample,
    sample_entries,
)
from .metrics import classification_metrics, confusion_png, topk_correct
from .samples import background_swap, object_voxels, voxel_batch
from .splits import load_or_make_splits, make_splits
from .train import ClassifierTrainer, ClassifyConfig, Sample, evaluate, load_model, sample_scores, top5, train_run

__all__ = [
    "ClassificationSet",
    "ClassifierTrainer",
    "ClassifyConfig",
    "Sample",
    "SampleEntry",
    "background_swap",
    "classification_metrics",
    "confusion_png",
    "evaluate",
    "lazy_samples",
    "load_model",
    "load_or_make_splits",
    "load_samples",
    "make_splits",
    "object_voxels",
    "open_classification",
    "photo_views",
    "read_sample",
    "sample_entries",
    "sample_scores",
    "top5",
    "topk_correct",
    "train_run",
    "voxel_batch",
]
