"""The paper's training schedules (``--preset paper``), one per task.

From perfception-paper.tex (the PeRFception paper):

=================  =========  ======  =====  =========================  ==========
task               steps      batch   lr     warm-up                    decay
=================  =========  ======  =====  =========================  ==========
segmentation       60,000     8       0.1    none                       cosine
3D classification  100,000    16      0.1    none                       cosine
2D classification  500 epochs 64      0.1    linear from 0, 50 epochs   cosine
=================  =========  ======  =====  =========================  ==========

All SGD with momentum 0.9; weight decay 1e-4 (the paper states it for 2D;
ours is the same for the others, MinkowskiEngine's default). 2D also has
label smoothing 0.005, no decay on biases and batch norms and zero-initialised
last batch norms, which are already our defaults. The 2D schedule is in
epochs: its steps are ``500 x ceil(training images / 64)``, known once the
training split is read (:func:`paper_2d_steps`).

The reference code at ``../shared/reference/perfception-a3c34d4`` holds the
Plenoxel half of PeRFception only, so these values are the paper's text;
where it is silent (segmentation and 3D warm-up, their weight decay) the
table says what we use.
"""

from __future__ import annotations

import math

from .config import SgdConfig

#: task -> the paper's SGD schedule (2D: per epoch, see :func:`paper_2d_steps`)
PAPER = {
    "segment": SgdConfig(steps=60_000, batch_size=8, lr=0.1, momentum=0.9, weight_decay=1e-4, warmup=0.0),
    "classify-3d": SgdConfig(steps=100_000, batch_size=16, lr=0.1, momentum=0.9, weight_decay=1e-4, warmup=0.0),
    "classify-2d": SgdConfig(steps=500, batch_size=64, lr=0.1, momentum=0.9, weight_decay=1e-4, warmup=0.1),
}
PAPER_2D_EPOCHS = 500


def paper_2d_steps(images: int, batch_size: int = 64, epochs: int = PAPER_2D_EPOCHS) -> int:
    """Steps of ``epochs`` passes over ``images`` training images at ``batch_size``."""
    return epochs * max(1, math.ceil(images / batch_size))


def projected_line(steps: int, seconds_per_step: float, threads: int, measured: int) -> str:
    """One line: what ``steps`` at the measured rate take on this machine."""
    total = steps * seconds_per_step
    h, m = divmod(round(total / 60), 60)
    return (
        f"projected: {steps:,} steps x {seconds_per_step:.2f} s/step (median of {measured} steps after 3 warm-up, "
        f"{threads} thread{'s' if threads != 1 else ''}) = {h} h {m:02d} min on this machine"
    )


def add_preset_argument(parser) -> None:
    """``--preset default|paper`` on a training program's ``train``."""
    parser.add_argument(
        "--preset",
        choices=("default", "paper"),
        default="default",
        help="paper: the paper's schedule for the task (steps, batch, lr, warm-up; see perfception/learn/presets.py); "
        "the options given override it. A run prints its projected time after its first steps",
    )
