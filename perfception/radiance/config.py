"""Every option of a fit, by concern (:class:`FitConfig` and its groups),
their flat names, and the named constant backgrounds; the presets built
from them are :mod:`.presets`. Torch-free."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

from ..errors import InputError
from ..options import (
    ConfigError,
    JsonConfig,
    fraction,
    nest,
    nonnegative,
    option,
    positive,
    short_names,
)
from ..run.config import RunConfig

Background = Literal["white", "black", "gray", "random"]
_HOLDOUT = re.compile(r"(every|evenly):[1-9][0-9]*|split")


@dataclass(frozen=True)
class LRSchedule(JsonConfig):
    """A learning rate per step, svox2's ``get_expon_lr_func``: log-linear
    from ``lr_init`` to ``lr_final`` over ``decay_steps``, optionally after a
    delay in which it ramps up from ``lr_init * delay_mult`` along a quarter sine.

    Attributes:
    lr_init: learning rate at step 0 (after the delay).
    lr_final: learning rate from ``decay_steps`` on.
    decay_steps: steps of the log-linear decay.
    delay_steps: steps of the quarter-sine ramp-up (0: none).
    delay_mult: share of the rate at step 0 of the ramp.
    """

    lr_init: float = nonnegative()
    lr_final: float = nonnegative()
    decay_steps: int = positive()
    delay_steps: int = nonnegative(0)
    delay_mult: float = nonnegative(1.0)

    def __post_init__(self):
        super().__post_init__()
        if (self.lr_init == 0) != (self.lr_final == 0):
            raise ConfigError(
                "lr_final" if self.lr_final == 0 else "lr_init",
                0.0,
                "a log-linear decay cannot reach or leave 0",
                "give both rates as 0 (frozen) or both above 0",
            )

    def __call__(self, step: int) -> float:
        if step < 0 or (self.lr_init == 0 and self.lr_final == 0):
            return 0.0
        if self.delay_steps > 0:
            ramp = math.sin(0.5 * math.pi * min(max(step / self.delay_steps, 0.0), 1.0))
            delay = self.delay_mult + (1 - self.delay_mult) * ramp
        else:
            delay = 1.0
        t = min(max(step / max(self.decay_steps, 1), 0.0), 1.0)
        return delay * math.exp(math.log(self.lr_init) * (1 - t) + math.log(self.lr_final) * t)


@dataclass(frozen=True)
class BackgroundConfig(JsonConfig):
    """What lies behind the grid: a constant colour, or the background model
    (svox2's multi-sphere image, as PeRFception fits CO3D) with its training.

    Attributes:
        color: the constant background: ``white``, ``black``, ``gray`` or
            ``random`` (a new colour per ray and step); with the model it is
            only what transparent training images are composited over.
        eval_color: the background of test renders and metrics.
        layers: shells of the model (0: no model, the constant ``color``).
        resolution: rows H of each shell's equirectangular image (2H columns).
        brightness: the colour behind the last shell.
        init_density: starting density of every texel.
        threshold: texels below this density are dropped at the first upsample.
        lr_density: the model's density learning-rate schedule (RMSProp).
        lr_color: the model's colour learning-rate schedule (RMSProp).
        lambda_tv_density: TV weight on the model's density.
        lambda_tv_color: TV weight on the model's colour.
        tv_fraction: share of the texels whose TV enters each step.
        foreground_delay_steps: steps at the start that render and fit the
            background model alone (the foreground is skipped so the background settles first).
    """

    color: Background = "black"
    eval_color: Background = "black"
    layers: int = nonnegative(0)
    resolution: int = 64
    brightness: float = nonnegative(0.5)
    init_density: float = nonnegative(0.1)
    threshold: float = nonnegative(1.0)
    lr_density: LRSchedule = LRSchedule(3.0, 3e-3, 250000)
    lr_color: LRSchedule = LRSchedule(0.1, 5e-6, 250000)
    lambda_tv_density: float = nonnegative(1e-3)
    lambda_tv_color: float = nonnegative(1e-3)
    tv_fraction: float = fraction(0.01)
    foreground_delay_steps: int = nonnegative(0)

    def __post_init__(self):
        super().__post_init__()
        if self.layers == 1 or (self.layers and self.resolution < 2):
            raise ConfigError(
                "layers",
                self.layers,
                "a background model needs 2 or more layers of 2 or more rows",
                "give 0 (no model) or 2 or more layers",
            )


@dataclass(frozen=True)
class AlignConfig(JsonConfig):
    """Options of the photometric alignment.

    Attributes:
        max_side: renders and photographs are resized so their longest side
            is at most this many pixels (the odometry adds its own pyramid).
        rounds: render-then-align rounds per camera.
        iterations: Gauss-Newton iterations per pyramid level, coarse to fine
            (levels whose short side would fall under 48 pixels are left out:
            so few pixels make the warp diverge).
        max_rotation_deg: a correction rotating the camera more than this is refused.
        max_translation: a correction moving the camera more than this share
            of the render's median depth is refused.
        depth_diff: share of the median depth within which a warped pixel's
            depth must agree with the render's depth there to be used
            (occlusion test).
        min_alpha: pixels the grid covers less than this are not used (holes
            and background).
    """

    max_side: int = positive(320)
    rounds: int = positive(2)
    iterations: tuple[int, ...] = (20, 10, 5)
    max_rotation_deg: float = positive(5.0)
    max_translation: float = positive(0.1)
    depth_diff: float = positive(0.035)
    min_alpha: float = fraction(0.5)


@dataclass(frozen=True)
class FitAlignConfig(AlignConfig):
    """When the training cameras are aligned to the grid (photometric pose
    refinement, :mod:`.camera_alignment`, whose options these extend), and
    whether the held-out views are scored at refined poses too.

    Attributes:
        steps: steps at which every training camera is aligned to the grid so
            far; for scans whose poses come from depth tracking.
        eval: also score every held-out view after aligning its camera to the
            fitted scene (the pose-refined protocol of BARF and nerfstudio's
            camera optimiser), reported beside the recorded poses' figures as
            ``aligned_psnr_mean``; ``psnr_mean`` stays that of the recorded poses.
        interpolate: also score every held-out view at its recorded pose moved
            by the training cameras' alignment corrections, interpolated in
            capture order between the aligned frames before and after it (no
            held-out photograph is used; for sequences, whose pose errors
            drift), reported as ``interpolated_psnr_mean``; needs ``steps``.
    """

    steps: tuple[int, ...] = ()
    eval: bool = False
    interpolate: bool = False

    def __post_init__(self):
        super().__post_init__()
        if self.interpolate and not self.steps:
            raise ConfigError(
                "interpolate",
                self.interpolate,
                "has no corrections to interpolate without alignment steps",
                "give ${align.steps} too (e.g. 225,450,900,1800,3600,5400 for 9,000 steps)",
            )


@dataclass(frozen=True)
class GridConfig(JsonConfig):
    """The grid a fit starts from and how it grows and shrinks.

    Attributes:
        resolution: initial grid resolution R (R^3 voxels over the scene cube).
        init: ``"grid"`` (an init grid from init_from_depth), ``"dense"`` (every
            voxel of the cube around the cameras' target) or ``"auto"``
            (grid when one is given).
        init_density: starting density of the initial voxels (0.1).
        object_margin: the dense object cube's half-size over the largest object
            that fits the narrowest view (more takes in more of the surroundings).
        upsample_steps: steps at which the grid is resampled at twice the resolution.
        upsample_threshold: density below which voxels are dropped when upsampling.
        prune_steps: steps with a prune-only pass (ScanNet recipe).
        prune_threshold: density below which a prune pass drops voxels.
        prune_dilate: 3x3x3 dilations of the kept set after a prune/upsample.
        density_dtype: ``float32`` or ``float16`` density in the scene file.
    """

    resolution: int = option(64, at_least=2)
    init: Literal["auto", "grid", "dense"] = "auto"
    init_density: float = nonnegative(0.1)
    object_margin: float = option(1.05, at_least=0.1)
    upsample_steps: tuple[int, ...] = ()
    upsample_threshold: float = nonnegative(5.0)
    prune_steps: tuple[int, ...] = ()
    prune_threshold: float = nonnegative(5.0)
    prune_dilate: int = nonnegative(2)
    density_dtype: Literal["float32", "float16"] = "float32"


@dataclass(frozen=True)
class OptimConfig(JsonConfig):
    """The optimiser: rays per step and RMSProp on the grid's values.

    Attributes:
        batch_size: rays per step.
        lr_density: the density's learning-rate schedule (RMSProp).
        lr_sh: the SH coefficients' learning-rate schedule (RMSProp).
        rms_beta: RMSProp decay.
    """

    batch_size: int = positive(4096)
    lr_density: LRSchedule = LRSchedule(30.0, 0.05, 250000, 15000, 0.01)
    lr_sh: LRSchedule = LRSchedule(1e-2, 5e-6, 250000, 0, 0.01)
    rms_beta: float = fraction(0.95)


@dataclass(frozen=True)
class LossConfig(JsonConfig):
    """The regularisers added to the photometric loss.

    Attributes:
        lambda_tv_density: TV weight on density.
        lambda_tv_sh: TV weight on the SH coefficients.
        tv_fraction: share of the voxels whose TV enters each step.
        lambda_sparsity: Cauchy sparsity weight on samples.
        lambda_beta: beta loss weight on foreground transmittance (object scenes).
    """

    lambda_tv_density: float = nonnegative(5e-5)
    lambda_tv_sh: float = nonnegative(5e-3)
    tv_fraction: float = fraction(0.01)
    lambda_sparsity: float = nonnegative(1e-10)
    lambda_beta: float = nonnegative(0.0)


@dataclass(frozen=True)
class ViewsConfig(JsonConfig):
    """Which frames a fit reads, at what size, and which it holds out.

    Attributes:
        image_size: (width, height) frames are resized to, or None.
        max_image_side: without image_size: frames are resized (keeping the
            first frame's aspect) so their longest side is at most this (None: as they are).
        near_clip: rays start at this share of the camera's distance to the cube
            centre (the reference's CO3D near clip of 0.35, whose unit is the median
            camera distance); matters only for cameras inside the cube.
        holdout: ``"every:N"`` (every Nth frame), ``"evenly:N"`` (N evenly
            spaced frames) or ``"split"`` (the data set's own test split).
        max_frames: at most this many frames, evenly spaced.
        object_frames: first drop the frames an object capture should not fit
            with (image size over 10 % from the median, cameras over 5x the
            median distance away, repeated poses; PeRFception's CO3D reading).
    """

    image_size: tuple[int, int] | None = None
    max_image_side: int | None = positive(None)
    near_clip: float = fraction(0.0)
    holdout: str = "every:10"
    max_frames: int = positive(1500)
    object_frames: bool = False

    def __post_init__(self):
        super().__post_init__()
        if not _HOLDOUT.fullmatch(self.holdout):
            raise ConfigError("holdout", self.holdout, "is not every:N, evenly:N or split", "write it like every:10")
        if self.image_size is not None and min(self.image_size) <= 0:
            raise ConfigError("image_size", self.image_size, "must be positive", "write it like 320x240")


@dataclass(frozen=True)
class FitRunConfig(RunConfig):
    """Where and how a fit runs, and what it leaves on the way.

    Attributes:
        eval_every: steps between held-out PSNR probes on the first test view
            (``test_psnr`` in the run's log and progress line; 0: never).
        seed: seeds ray sampling and TV voxel choice.
        backend: ``auto``, ``kernel`` or ``torch``.
    """

    checkpoint_every: int = 500
    checkpoint_seconds: float = 60.0
    eval_every: int = nonnegative(0)
    backend: Literal["auto", "kernel", "torch"] = "auto"


@dataclass(frozen=True)
class FitConfig(JsonConfig):
    """Every option of a fit, by concern.

    Attributes:
        preset: the preset these values started from.
        steps: total optimisation steps.
        grid: the starting grid, its upsampling and pruning.
        optim: rays per step and RMSProp.
        loss: the regularisers' weights.
        background: what lies behind the grid (a constant colour or the model).
        align: camera alignment during the fit and at evaluation.
        views: the frames read, their size and the held-out split.
        run: checkpoints, probes, seed, backend and device.
    """

    preset: str = "quick"
    steps: int = positive(1500)
    grid: GridConfig = GridConfig()
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    background: BackgroundConfig = BackgroundConfig()
    align: FitAlignConfig = FitAlignConfig()
    views: ViewsConfig = ViewsConfig()
    run: FitRunConfig = FitRunConfig()

    def __post_init__(self):
        super().__post_init__()
        for name, steps in (
            ("grid.upsample_steps", self.grid.upsample_steps),
            ("grid.prune_steps", self.grid.prune_steps),
            ("align.steps", self.align.steps),
        ):
            if any(s < 0 or s > self.steps for s in steps):
                raise ConfigError(name, steps, f"must lie in [0, steps={self.steps}]", "move the steps")

    @classmethod
    def from_json(cls, data: dict):
        """A config as :meth:`to_json` wrote it; one written before the options
        were nested (every option at the top) is read too."""
        return super().from_json(nest(data, SHORT_NAMES) if isinstance(data, dict) else data)


#: each nested option's short name (its own, and its name before the options
#: were nested): ``--resolution`` for ``--grid.resolution``, and
#: ``preset("quick", resolution=32)``
SHORT_NAMES = {
    **short_names(
        {"grid": GridConfig, "optim": OptimConfig, "loss": LossConfig, "views": ViewsConfig, "run": FitRunConfig}
    ),
    "foreground_delay_steps": "background.foreground_delay_steps",
}


#: the short flag of each dotted option (for the command line)
SHORT_FLAGS = {dotted: short for short, dotted in SHORT_NAMES.items()}


def background_color(name: str, n: int, generator, device="cpu"):
    """(n, 3) background colours for a training step or an evaluation."""
    import torch

    if name == "random":
        return torch.rand(n, 3, generator=generator).to(device)
    return torch.full((n, 3), background_value(name), device=device)


#: The constant backgrounds by name (grey, 0.5, also stands for ``random`` in stored scenes).
BACKGROUND_VALUES = {"white": 1.0, "black": 0.0, "gray": 0.5}


def background_value(name: str, random_as: float | None = None) -> float:
    """The grey level of a named constant background; ``random`` is refused
    unless ``random_as`` says what stands for it (a stored scene's colour)."""
    if name == "random" and random_as is not None:
        return random_as
    if name not in BACKGROUND_VALUES:
        raise InputError(None, f"unknown background {name!r}", "use white, black, gray or random")
    return BACKGROUND_VALUES[name]
