"""Fitting a Plenoxel grid to posed images: the optimisation loop.

Each step draws a batch of training rays (:class:`~.views.RaySampler`), runs
the fused training step (colour MSE, Cauchy sparsity and beta losses, both
backends behind :class:`~.step.TrainStep`), adds the sparse TV gradient,
and takes one RMSProp step per parameter group on the voxels the step
touched. Upsampling, pruning and the alignment of the training cameras to
the grid (:mod:`.camera_alignment`) happen at configured steps. The state
(grid, optimiser, random generator, step, camera poses) is checkpointed atomically every
``checkpoint_every`` steps, at most one per ``checkpoint_seconds``, so a killed run
resumes where it stopped and continues exactly the same run.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import torch

from ...errors import InputError
from ...geometry.normalization import Normalization
from ...geometry.voxel_index import grid_coords, linear_index
from ...progress import Progress
from ...resources import require_memory
from ..config import FitConfig, background_color, background_value
from ..grid.memory import grid_bytes
from ..grid.plenoxel_grid import PlenoxelGrid
from ..render.backend import Backend
from ..render.background import Background
from ..render.rays import to_grid_space
from .background_step import BackgroundStep
from .camera_alignment import align_cameras, summarize
from .losses import add_tv_grads_, sample_tv_rows, tv_norm
from .optim import RMSProp, rmsprop_step_rows
from .step import TrainStep, composite_step, union_rows
from .views import RaySampler, ViewSet

#: what may happen at a scheduled step, in the order it happens
EVENTS = ("upsample", "prune", "align")


def event_schedule(config: FitConfig) -> dict[int, tuple[str, ...]]:
    """Step -> the events (:data:`EVENTS`) that run before that step: the
    configured upsample, prune and camera-alignment steps."""
    at = {"upsample": config.grid.upsample_steps, "prune": config.grid.prune_steps, "align": config.align.steps}
    out: dict[int, list] = {}
    for event in EVENTS:
        for step in at[event]:
            out.setdefault(step, []).append(event)
    return {step: tuple(events) for step, events in sorted(out.items())}


class Fitter:
    """The optimisation state of one fit and the loop that advances it."""

    def __init__(self, config: FitConfig, train: ViewSet, grid: PlenoxelGrid, background: Background | None = None):
        self.config = config
        self.device = torch.device(config.run.device)
        self.views = train
        self.sampler = RaySampler(train, self.device)
        self.grid = grid.to(self.device)
        b = config.background
        if background is None and b.layers > 0:
            background = Background.empty(b.layers, b.resolution, b.init_density, b.brightness)
        #: the background model (None: the constant ``config.background.color``)
        self.background = None if background is None else background.to(self.device)
        self._background_dropped = False
        self.step = 0
        self.train_seconds = 0.0
        #: the part of ``train_seconds`` spent aligning cameras (not stepping)
        self.align_seconds = 0.0
        self.samples_in_box = 0
        self.samples_used = 0
        self.generator = torch.Generator().manual_seed(config.run.seed)
        #: resolved once for the run and passed to every op (recorded in the metrics)
        self.backend = Backend.of(config.run.backend, self.device)
        self.train_step = TrainStep(self.backend)
        self.background_step = BackgroundStep(self.backend)
        self._new_optimizers()
        #: the steps this run was resumed from (one entry per resume of a killed run)
        self.resumed_from: list = []
        #: seconds spent in each phase of a step, summed over this process's steps, and
        #: writing checkpoints (``checkpoint``, which ``train_seconds`` leaves out)
        self.phase_seconds: dict = {}
        #: one summary per camera-alignment pass (:func:`.camera_alignment.summarize` and its step)
        self.alignments: list = []
        #: step -> the events run before it (:func:`event_schedule`)
        self.schedule = event_schedule(config)
        #: (camera, target image) a held-out PSNR is probed on every ``eval_every`` steps, or None
        self.probe = None
        self._show_progress = False

    def _new_optimizers(self) -> None:
        self.opt_density = RMSProp(self.grid.density, self.config.optim.rms_beta)
        self.opt_sh = RMSProp(self.grid.sh, self.config.optim.rms_beta)
        if self.background is not None and not hasattr(self, "opt_bg_density"):
            self.opt_bg_density = RMSProp(self.background.density.reshape(-1), self.config.optim.rms_beta)
            self.opt_bg_color = RMSProp(self.background.color.reshape(-1, 3), self.config.optim.rms_beta)

    # -- step-scheduled events ---------------------------------------------------
    def upsample(self) -> None:
        """The grid resampled at twice its resolution (voxels under the
        upsample threshold dropped); the background model drops its faint
        texels at the first one."""
        c = self.config
        self.grid = self.grid.resample(self.grid.resolution * 2, c.grid.upsample_threshold, c.grid.prune_dilate)
        if self.background is not None and not self._background_dropped:
            self.background = self.background.drop_below(c.background.threshold)
            self._background_dropped = True
        self._new_optimizers()

    def prune(self) -> None:
        """The voxels under the prune threshold dropped (the kept set dilated)."""
        c = self.config
        self.grid = self.grid.prune(c.grid.prune_threshold, c.grid.prune_dilate)
        self._new_optimizers()

    def callbacks(self) -> list:
        """What :func:`~perfception.run.job.run_steps` runs beside the steps:
        the scheduled events (:attr:`schedule`, before their step) and the
        held-out probe (after every ``eval_every``-th step)."""
        from ...run.job import Callback

        out = [Callback(self._run_events, at=frozenset(self.schedule), before=True)] if self.schedule else []
        if self.probe is not None and self.config.run.eval_every:
            out.append(Callback(lambda step: {"test_psnr": self.probe_psnr()}, every=self.config.run.eval_every))
        return out

    def _run_events(self, step: int) -> None:
        """The events scheduled before ``step``, timed into the training
        seconds (an alignment into its own too); refused when they leave no voxel."""
        for event in self.schedule.get(step, ()):
            start = time.perf_counter()
            self.align_cameras() if event == "align" else getattr(self, event)()
            seconds = time.perf_counter() - start
            self.train_seconds += seconds
            phase = "align" if event == "align" else "events"
            self.phase_seconds[phase] = self.phase_seconds.get(phase, 0.0) + seconds
            if event == "align":
                self.align_seconds += seconds
            if self.grid.num_voxels == 0:
                raise InputError(
                    None,
                    f"every voxel was pruned at step {step}",
                    "lower the prune/upsample threshold or check that the training views see the scene",
                )

    # -- one step --------------------------------------------------------------
    def advance(self) -> dict:
        """One step; returns its log entry: the step number after it, the
        batch's MSE, the voxel count and the lattice samples in the box and
        used. The scheduled events and probes are :meth:`callbacks`."""
        c = self.config
        clock = _PhaseClock(self.phase_seconds)
        bg = background_color(c.background.color, c.optim.batch_size, self.generator, self.device)
        rays, target = self.sampler.sample(c.optim.batch_size, self.generator, bg)
        grid = self.grid
        g = to_grid_space(rays, grid.world_to_grid, grid.resolution, c.views.near_clip)
        clock.lap("rays")
        if self.background is not None:
            res = self._background_step(g, target, clock)
            if res is None:  # the foreground is not rendered yet
                self.train_seconds += clock.total
                return self._log(self._last_mse, 0, 0)
        else:
            res = self.train_step(grid, g, target, bg, c.loss.lambda_sparsity, c.loss.lambda_beta)
        gd, gs, rows = res.grad_density, res.grad_sh, res.rows
        clock.lap("render_backward")
        if c.loss.lambda_tv_density > 0 or c.loss.lambda_tv_sh > 0:
            base = sample_tv_rows(grid, c.loss.tv_fraction, self.generator)
            norm = tv_norm(grid, c.loss.tv_fraction)
            tv_rows = add_tv_grads_(
                grid,
                gd,
                gs,
                weight_density=c.loss.lambda_tv_density,
                weight_sh=c.loss.lambda_tv_sh,
                base_rows=base,
                norm=norm,
                backend=self.backend,
            )
            clock.lap("tv")
            rows = union_rows(grid.num_voxels, rows, tv_rows)
            self.train_step.dirty(tv_rows)
            clock.lap("rows")
        rmsprop_step_rows(
            rows,
            grid.density,
            gd,
            self.opt_density,
            grid.sh,
            gs,
            self.opt_sh,
            lr_density=c.optim.lr_density(self.step),
            lr_sh=c.optim.lr_sh(self.step),
            backend=self.backend,
        )
        clock.lap("rmsprop")
        self.train_seconds += clock.total
        self.samples_in_box += res.samples_in_box
        self.samples_used += res.samples_used
        return self._log(res.mse, res.samples_in_box, res.samples_used)

    def align_cameras(self) -> dict:
        """Align every training camera to the grid as it is now (see
        :mod:`.camera_alignment`); rays are drawn from the aligned poses from
        then on. Returns the pass's figures (also kept in ``alignments``)."""
        c = self.config
        background = c.background.eval_color if self.background is None else self.background
        behind = np.full(3, background_value(c.background.eval_color, random_as=0.5), np.float32)
        images = (self.views.target(i, behind) for i in range(len(self.views)))
        bar = Progress(len(self.views), "aligning cameras", enabled=self._show_progress)
        found = align_cameras(
            self.grid,
            self.views.cameras,
            images,
            background=background,
            config=c.align,
            backend=self.backend,
            near_clip=c.views.near_clip,
            on_camera=bar.update,
        )
        bar.close()
        self._set_cameras([a.camera for a in found])
        entry = {"step": self.step, **summarize(found)}
        self.alignments.append(entry)
        return entry

    def _set_cameras(self, cameras: list) -> None:
        self.views = replace(self.views, cameras=cameras)
        self.sampler.set_cameras(cameras)

    def _log(self, mse: float, in_box: int, used: int) -> dict:
        entry = {"step": self.step + 1, "mse": mse, "voxels": self.grid.num_voxels, "samples": in_box, "used": used}
        self.step += 1
        return entry

    def probe_psnr(self) -> float:
        """The held-out PSNR (dB) of the probe view at the grid as it is."""
        from ..evaluate.metrics import psnr, render_camera

        camera, target = self.probe
        background = self.config.background.eval_color if self.background is None else self.background
        img = render_camera(self.grid, camera, background, self.backend, self.config.views.near_clip)
        return psnr(img.rgb, target)

    def _background_step(self, g, target: torch.Tensor, clock):
        """The background model's part of a step (:func:`composite_step`),
        its TV and its optimisers. Returns the foreground's
        :class:`~.step.StepResult`, or None while the foreground is delayed."""
        c, bg = self.config, self.background
        step = composite_step(
            self.train_step,
            self.background_step,
            self.grid,
            bg,
            g,
            target,
            lambda_sparsity=c.loss.lambda_sparsity,
            lambda_beta=c.loss.lambda_beta,
            foreground=self.step >= c.background.foreground_delay_steps,
        )
        self._last_mse = step.mse
        clock.lap("background")
        b = c.background
        self.background_step.add_tv(bg, b.lambda_tv_color, b.lambda_tv_density, b.tv_fraction, self.generator)
        self.background_step.update(
            bg,
            self.opt_bg_color,
            self.opt_bg_density,
            lr_color=b.lr_color(self.step),
            lr_density=b.lr_density(self.step),
        )
        clock.lap("background_optim")
        return step.foreground

    # -- the run layer's interface ---------------------------------------------
    def run(
        self,
        until: int | None = None,
        folder=None,
        checkpointer=None,
        show_progress: bool = True,
    ) -> None:
        """Advance to step ``until`` (default: the configured total), through
        :func:`perfception.run.job.run_steps`: checkpoints into ``folder``
        (a :class:`~perfception.run.job.RunFolder`) when ``checkpointer`` says."""
        from ...run.job import run_steps

        c = self.config
        until = c.steps if until is None else min(until, c.steps)
        self._show_progress = show_progress
        ema = [None]

        probed = [None]

        def postfix(entry: dict) -> str:
            ema[0] = entry["mse"] if ema[0] is None else 0.95 * ema[0] + 0.05 * entry["mse"]
            probed[0] = entry.get("test_psnr", probed[0])
            test = f", held-out {probed[0]:.2f} dB" if probed[0] is not None else ""
            return f"loss {entry['mse']:.5f} psnr {_psnr(ema[0]):.2f} dB{test}, {entry['voxels']} voxels"

        def timed(seconds: float) -> None:
            self.phase_seconds["checkpoint"] = self.phase_seconds.get("checkpoint", 0.0) + seconds

        run_steps(
            self,
            until,
            c.steps,
            folder,
            c,
            checkpointer,
            desc="fit",
            show_progress=show_progress,
            postfix=postfix,
            on_checkpoint=timed,
            callbacks=self.callbacks(),
        )

    def state_dict(self) -> dict:
        """Everything a resumed fit needs (tensors and plain values)."""
        g = self.grid
        state = {
            "step": self.step,
            "resolution": g.resolution,
            # voxels as int32 linear indices (4 bytes a voxel, not 24)
            "voxel_index": linear_index(g.coords.cpu(), g.resolution).to(torch.int32),
            "density": g.density.cpu(),
            "sh": g.sh.cpu(),
            "normalization": g.normalization.to_json(),
            "opt_density": self.opt_density.state_dict(),
            "opt_sh": self.opt_sh.state_dict(),
            "generator": self.generator.get_state(),
            "train_seconds": self.train_seconds,
            "align_seconds": self.align_seconds,
            "samples": [self.samples_in_box, self.samples_used],
            "resumed_from": self.resumed_from,
            "train_c2w": torch.from_numpy(np.stack([cam.c2w for cam in self.views.cameras])),
            "alignments": self.alignments,
        }
        if self.background is not None:
            b = self.background
            state["background"] = {
                "color": b.color.cpu(),
                "density": b.density.cpu(),
                "active": b.active.cpu(),
                "brightness": b.brightness,
                "dropped": self._background_dropped,
                "opt_density": self.opt_bg_density.avg_sq.cpu(),
                "opt_color": self.opt_bg_color.avg_sq.cpu(),
            }
        return state

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict`'s state (a checkpoint of this fit's
        options: the run layer checks them). A state whose arrays do not fit
        together, or that holds another number of training cameras, is an
        :class:`InputError`."""
        try:
            self._load_state(state)
        except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as e:
            if isinstance(e, InputError):
                raise
            raise InputError(
                None, f"the fit checkpoint's contents are inconsistent ({type(e).__name__})", "delete it to start over"
            ) from None

    def _load_state(self, state: dict) -> None:
        r = int(state["resolution"])
        require_memory(grid_bytes(r, len(state["voxel_index"])), f"the fit checkpoint's {r}^3 grid")
        norm = Normalization.from_json(state["normalization"])
        grid = PlenoxelGrid.from_coords(
            r, grid_coords(state["voxel_index"], r), norm, dens=state["density"], sh=state["sh"]
        )
        poses = state["train_c2w"].numpy()
        if len(poses) != len(self.views):
            raise InputError(
                None,
                f"the fit checkpoint holds {len(poses)} training cameras, the scene has {len(self.views)}",
                "resume on the scene it was written for, or delete the checkpoint to start over",
            )
        self.grid = grid.to(self.device)
        if "background" in state:
            b = state["background"]
            self.background = Background(b["color"], b["density"], b["active"], float(b["brightness"])).to(self.device)
            self._background_dropped = bool(b["dropped"])
            self.opt_bg_density = RMSProp(self.background.density.reshape(-1), self.config.optim.rms_beta)
            self.opt_bg_color = RMSProp(self.background.color.reshape(-1, 3), self.config.optim.rms_beta)
            self.opt_bg_density.avg_sq = b["opt_density"].to(self.device)
            self.opt_bg_color.avg_sq = b["opt_color"].to(self.device)
        self._new_optimizers()
        self.opt_density.load_state_dict(state["opt_density"])
        self.opt_sh.load_state_dict(state["opt_sh"])
        self.opt_density.avg_sq = self.opt_density.avg_sq.to(self.device)
        self.opt_sh.avg_sq = self.opt_sh.avg_sq.to(self.device)
        self.generator.set_state(state["generator"])
        self.step = int(state["step"])
        self.train_seconds = float(state["train_seconds"])
        self.align_seconds = float(state["align_seconds"])
        self.samples_in_box, self.samples_used = (int(v) for v in state["samples"])
        self.resumed_from = [int(v) for v in state["resumed_from"]] + [self.step]
        self._set_cameras([replace(cam, c2w=m) for cam, m in zip(self.views.cameras, poses)])
        self.alignments = list(state["alignments"])


def _psnr(mse: float) -> float:
    return -10 * math.log10(max(mse, 1e-12))


class _PhaseClock:
    """Adds the time since the last lap to ``into[name]`` at each lap."""

    def __init__(self, into: dict):
        self.into = into
        self.start = self.last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.into[name] = self.into.get(name, 0.0) + now - self.last
        self.last = now

    @property
    def total(self) -> float:
        return self.last - self.start
