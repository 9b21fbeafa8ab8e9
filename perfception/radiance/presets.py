"""The fit presets (``scannet``, ``co3d``, ``object-quick``, ``quick``) and
overrides on them, a new step count rescaling a preset's schedule.

Values follow PeRFception's released configs on top of svox2's defaults
(see ``../shared/reference/plenoxels-notes.md``). Where the paper and the
code differ we take the code: ScanNet prunes at sigma < 5 (paper: 1.28),
CO3D prunes at sigma < 20 when upsampling (paper: 1.28). ``co3d`` and
``object-quick`` fit object captures with the background model (16 shells;
512 rows for co3d as the paper, 64 for object-quick, where at 2 CPU cores'
step budget a finer background learns too slowly to pay: on the fox
sample 64 rows gave 19.1 dB held-out against 18.4 dB for 128 at 3,000 steps).
Torch-free.
"""

from __future__ import annotations

from dataclasses import replace

from ..errors import InputError
from ..options import ConfigError, apply_overrides, nest
from .config import (
    SHORT_NAMES,
    BackgroundConfig,
    FitConfig,
    GridConfig,
    LossConfig,
    LRSchedule,
    OptimConfig,
    ViewsConfig,
)


def _scaled(cfg: FitConfig, steps: int) -> FitConfig:
    """A preset compressed to ``steps``: event steps, the foreground delay and
    every schedule scale along."""
    if not steps > 0:  # said as the option given, not as a schedule it would have scaled
        raise ConfigError("steps", steps, "must be positive", "give a value above 0")
    s = steps / cfg.steps

    def sched(lr: LRSchedule) -> LRSchedule:
        return replace(lr, decay_steps=max(1, int(lr.decay_steps * s)), delay_steps=int(lr.delay_steps * s))

    def at(events: tuple) -> tuple:
        return tuple(int(round(x * s)) for x in events)

    bg = cfg.background
    return replace(
        cfg,
        steps=steps,
        grid=replace(cfg.grid, upsample_steps=at(cfg.grid.upsample_steps), prune_steps=at(cfg.grid.prune_steps)),
        align=replace(cfg.align, steps=at(cfg.align.steps)),
        optim=replace(cfg.optim, lr_density=sched(cfg.optim.lr_density), lr_sh=sched(cfg.optim.lr_sh)),
        background=replace(
            bg,
            lr_density=sched(bg.lr_density),
            lr_color=sched(bg.lr_color),
            foreground_delay_steps=int(round(bg.foreground_delay_steps * s)),
        ),
    )


#: Minutes on 2 CPU cores: a coarse grid and a compressed schedule (the defaults).
_QUICK = FitConfig(
    optim=OptimConfig(
        lr_density=LRSchedule(30.0, 0.05, 1500 * 5, 300, 0.01), lr_sh=LRSchedule(1e-2, 5e-6, 1500 * 5, 0, 0.01)
    )
)

#: PeRFception ScanNet: 256^3 from the depth init, 51,200 steps, one prune at 25,600.
_SCANNET = FitConfig(
    preset="scannet",
    steps=51200,
    grid=GridConfig(resolution=256, init="grid", prune_steps=(25600,), prune_threshold=5.0),
    optim=OptimConfig(batch_size=5000),
    background=BackgroundConfig(color="black", eval_color="black"),
    views=ViewsConfig(image_size=(640, 480), holdout="evenly:20"),
)

#: PeRFception CO3D: 128^3 for 25,600 steps, upsample to 256^3, 51,200 more.
_CO3D = FitConfig(
    preset="co3d",
    steps=76800,
    grid=GridConfig(resolution=128, init="dense", upsample_steps=(25600,), upsample_threshold=20.0),
    optim=OptimConfig(batch_size=5000),
    loss=LossConfig(lambda_beta=1e-5),
    background=BackgroundConfig(
        color="random", eval_color="white", layers=16, resolution=512, foreground_delay_steps=1000
    ),
    views=ViewsConfig(holdout="every:10", max_image_side=800, near_clip=0.35, object_frames=True),
)

# Object captures in minutes on 2 CPU cores (at most 10 at about 480 px):
# the co3d recipe (background model, foreground delay, beta, coarse to fine
# with co3d's upsample threshold of 20) on 64^3 -> 128^3 with a compressed
# schedule, a 16-layer background of 64 rows, and a cube 1.5x the object
# that fits the narrowest view, so the surroundings next to the object (a
# table, the wall behind it) are fitted by the grid, with parallax, rather
# than by the background shells. On the fox sample (50 photos, 1080x1920,
# every 10th held out) the larger cube gave 21.1 dB held-out against 19.5 dB
# at 1.05, in 6 minutes end to end.
_OBJECT_QUICK = replace(
    _CO3D,
    preset="object-quick",
    steps=5000,
    grid=replace(_CO3D.grid, resolution=64, upsample_steps=(2000,), object_margin=1.5),
    optim=replace(
        _CO3D.optim,
        batch_size=4096,
        lr_density=LRSchedule(30.0, 0.05, 25000, 500, 0.01),
        lr_sh=LRSchedule(1e-2, 5e-6, 25000, 0, 0.01),
    ),
    views=replace(_CO3D.views, max_image_side=480),
    # 10x the reference's background density rate: at 5,000 steps the
    # reference's 3 leaves the shells nearly transparent for most of the
    # fit (fox: 22.3 dB held-out at 3, 23.5 dB at 30).
    background=replace(
        _CO3D.background,
        resolution=64,
        lr_density=LRSchedule(30.0, 3e-2, 25000),
        lr_color=LRSchedule(0.1, 5e-6, 25000),
        foreground_delay_steps=167,
    ),
)

PRESETS = {"scannet": _SCANNET, "co3d": _CO3D, "object-quick": _OBJECT_QUICK, "quick": _QUICK}


def preset(name: str, **overrides) -> FitConfig:
    """A preset with fields overridden (every value given is applied, ``None``
    included; a nested schedule as a dict of its fields); a new ``steps``
    rescales the preset's schedule first (:func:`with_overrides`)."""
    if name not in PRESETS:
        raise InputError(None, f"unknown preset {name!r}", f"choose one of {', '.join(PRESETS)}")
    return with_overrides(PRESETS[name], overrides)


def with_overrides(cfg: FitConfig, overrides: dict) -> FitConfig:
    """``cfg`` with ``overrides`` applied (nested options as dicts of their
    group, or by their :data:`SHORT_NAMES`); a new ``steps`` scales the
    event steps and schedules with it (unless they are given too)."""
    overrides = nest(overrides, SHORT_NAMES)
    steps = overrides.pop("steps", None)
    if steps is not None and steps != cfg.steps:
        cfg = _scaled(cfg, int(steps))
    return apply_overrides(cfg, overrides)
