"""What the segmentation and classification trainers share: the SGD state,
one step's bookkeeping, the state a checkpoint holds, the run folder
(:mod:`perfception.run.job`) and the trained-model file.

A trainer subclasses :class:`SgdTrainer` and gives ``train_step()`` (one
optimisation step on a fresh batch, returning its log entry without the step
number); the run layer does the rest. A run folder holds ``checkpoint.pt``
(removed when the run finishes), ``train_log.jsonl`` (one line per step),
``model.pt`` and ``config.json`` (the options, written last).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..io import read_json
from ..run.job import Callback, RunFolder, run_steps
from ..run.state import load_state, save_state
from .allocator import keep_freed_memory
from .distributed import Ranks, convert_sync_batch_norm, sample_rng
from .loading import SceneCache, step_batches
from .presets import projected_line

#: steps timed before and for a run's projected time
WARMUP_STEPS, MEASURED_STEPS = 3, 5

MODEL_FILE = "model.pt"


class SgdTrainer:
    """The state every trainer shares: ``cfg`` (with ``optim``, a
    :class:`~.config.SgdConfig`, and ``run``, a :class:`~.config.TrainRunConfig`),
    the model, its SGD optimiser and schedule (:meth:`.SgdConfig.lr_factor`),
    the random generator, the step count and the training seconds. A
    subclass names its ``program`` and its files' format tags."""

    program = "train"
    checkpoint_format = "perfception-training-checkpoint"
    model_format = "perfception-trained-model"
    #: DataLoader processes that make the next batches (0: this process; see :meth:`hold`)
    workers = 0
    _batches = None

    def __init__(self, cfg, model: torch.nn.Module, ranks: Ranks = Ranks()):
        if cfg.run.keep_freed_memory:
            keep_freed_memory()
        if cfg.optim.batch_size < ranks.world:
            raise InputError(
                None,
                f"batch size {cfg.optim.batch_size} is smaller than the {ranks.world} ranks",
                "give each rank at least one sample: --batch-size of at least the number of ranks",
            )
        self.cfg, self.model, self.ranks = cfg, convert_sync_batch_norm(model, ranks), ranks
        self.opt = torch.optim.SGD(self.param_groups(), lr=cfg.optim.lr, momentum=cfg.optim.momentum)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, cfg.optim.lr_factor)
        self.rng = np.random.default_rng(cfg.run.seed)
        self.step = 0
        self.seconds = 0.0

    def hold(self, scenes: Sequence, workers: int = 0) -> Sequence:
        """``scenes`` as the trainer keeps them (a list, or the
        :class:`.loading.SceneCache` itself, its byte budget shared out among
        ``workers`` processes, each of which keeps its own), and the workers
        :meth:`next_batch` makes batches in."""
        self.workers = workers
        if not isinstance(scenes, SceneCache):
            return list(scenes)
        if workers > 0:
            scenes.budget_bytes = max(1, scenes.budget_bytes // workers)
        return scenes

    def next_batch(self):
        """The next step's batch: the subclass's ``batch_arrays(step)``, from
        the step a run starts at (a resumed one's too), made ahead in
        :attr:`workers` processes (:func:`.loading.step_batches`)."""
        if self._batches is None:
            self._batches = step_batches(self.batch_arrays, self.step, self.cfg.optim.steps, self.workers)
        return next(self._batches)

    def param_groups(self) -> list:
        """The optimiser's parameter groups: every parameter with the weight decay."""
        return [{"params": list(self.model.parameters()), "weight_decay": self.cfg.optim.weight_decay}]

    def train_step(self) -> dict:
        raise NotImplementedError

    def postfix(self, entry: dict) -> str:
        """The progress line's figures after a step of log ``entry``."""
        return f"loss {entry['loss']:.3f}"

    def advance(self) -> dict:
        """One step (``train_step``), timed and counted; its log entry."""
        self.model.train()
        start = time.perf_counter()
        entry = self.train_step()
        self.step += 1
        self.seconds += time.perf_counter() - start
        return {"step": self.step, **entry, "lr": self.sched.get_last_lr()[0]}

    def optimise(self, loss: torch.Tensor) -> None:
        """Back-propagate ``loss`` and take one optimiser and schedule step."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.ranks.sum_gradients(self.model)
        self.opt.step()
        self.sched.step()

    def share(self, picks, step: int | None = None) -> list:
        """This rank's part of the global batch ``picks`` of ``step`` (default:
        the next): ``[(generator, item)]``, each position with its own
        generator (:func:`..distributed.sample_rng`)."""
        step = self.step if step is None else step
        return [(sample_rng(self.cfg.run.seed, step, k), x) for k, x in self.ranks.share(list(picks))]

    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "seconds": self.seconds,
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict) -> None:
        try:
            self.model.load_state_dict(state["model"])
            self.opt.load_state_dict(state["optimizer"])
            self.sched.load_state_dict(state["scheduler"])
            self.rng.bit_generator.state = state["rng"]
            self.step, self.seconds = int(state["step"]), float(state["seconds"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise InputError(
                None,
                f"the training checkpoint does not fit this network ({type(e).__name__})",
                "delete it to start over",
            ) from None

    def model_state(self) -> dict:
        return {
            "config": self.cfg.to_json(),
            "model": self.model.state_dict(),
            "step": self.step,
            "seconds": self.seconds,
        }


def train_in_folder(
    out: Path,
    trainer: SgdTrainer,
    resume: bool = False,
    show_progress: bool = True,
    extra: dict | None = None,
    inputs: Iterable = (),
) -> SgdTrainer:
    """Train into the run folder ``out`` (see the module docstring):
    continue its checkpoint with ``resume`` (a finished run of the same
    options is left as it is), and at the end write ``model.pt`` and
    ``config.json`` (the options and ``extra``). ``inputs``: the files the
    run reads (the folder may not hold them)."""
    cfg = trainer.cfg
    if not trainer.ranks.main:
        return _train_beside(Path(out), trainer, resume)
    folder = RunFolder.open(out, trainer.program, trainer.checkpoint_format, "training run", inputs, resume)
    finished = folder.begin(cfg, (MODEL_FILE,), resume)
    if resume and not finished:
        folder.resume(trainer, cfg)
    trainer.ranks.barrier()  # the others may read the checkpoint now
    if finished:
        model = _model_part(folder.path / MODEL_FILE, trainer.model_format)
        trainer.load_state_dict({**trainer.state_dict(), **model})
        trainer.ranks.barrier()
        return trainer
    steps = cfg.optim.steps
    projection = ProjectedTime(trainer.step, steps, print if show_progress else None)
    run_steps(
        trainer,
        steps,
        steps,
        folder,
        cfg,
        cfg.run.checkpointer(),
        desc=trainer.program,
        show_progress=show_progress,
        postfix=trainer.postfix,
        callbacks=(Callback(projection, every=1),),
    )
    if trainer.step >= steps:
        save_state(folder.path / MODEL_FILE, trainer.model_state(), trainer.model_format)
        folder.finish(cfg, extra)
    trainer.ranks.barrier()
    return trainer


def _train_beside(out: Path, trainer: SgdTrainer, resume: bool) -> SgdTrainer:
    """A rank other than 0: the same steps, nothing written; on ``resume``
    it starts from rank 0's checkpoint in ``out`` (read after rank 0 has
    opened the folder)."""
    trainer.ranks.barrier()  # rank 0 has claimed and checked the folder
    checkpoint = out / "checkpoint.pt"
    if resume and checkpoint.exists():
        trainer.load_state_dict(load_state(checkpoint, trainer.checkpoint_format, "training checkpoint", "train again"))
    elif resume and (out / MODEL_FILE).exists():  # finished: rank 0 does nothing either
        trainer.ranks.barrier()
        return trainer
    steps = trainer.cfg.optim.steps
    run_steps(trainer, steps, steps, None, trainer.cfg, None, show_progress=False)
    trainer.ranks.barrier()
    return trainer


class ProjectedTime:
    """After each step (a :class:`~perfception.run.job.Callback`): once
    :data:`WARMUP_STEPS` + :data:`MEASURED_STEPS` steps have run, the median
    of the measured steps' seconds times the run's steps, printed once
    (``report``, if given) and logged with that step (``projected_seconds``).
    A run with fewer steps left is not projected."""

    def __init__(
        self,
        start: int,
        total: int,
        report: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ):
        self.total, self.report, self.clock = total, report, clock
        self.enabled = total - start > WARMUP_STEPS + MEASURED_STEPS
        self.times: list[float] = []
        self.last = clock()

    def __call__(self, step: int) -> dict | None:
        if not self.enabled:
            return None
        now = self.clock()
        self.times.append(now - self.last)
        self.last = now
        if len(self.times) != WARMUP_STEPS + MEASURED_STEPS:
            return None
        per_step = float(np.median(self.times[WARMUP_STEPS:]))
        if self.report is not None:
            self.report(projected_line(self.total, per_step, torch.get_num_threads(), MEASURED_STEPS))
        return {"projected_seconds": round(per_step * self.total, 1), "seconds_per_step": round(per_step, 4)}


def _model_part(path: Path, fmt: str) -> dict:
    state = load_state(path, fmt, "trained model", "train again")
    return {"model": state["model"], "step": state["step"], "seconds": state["seconds"]}


def model_device(model: torch.nn.Module) -> torch.device:
    """Where ``model``'s parameters live: inputs are built there, outputs
    brought back to the CPU (eval and predict are device-clean)."""
    return next(model.parameters()).device


def load_trained(run_or_file: Path, fmt: str, config_cls, build: Callable, program: str):
    """(model in eval mode on the CPU, config) of a finished run folder or
    its ``model.pt``; ``build(config)`` makes the untrained network."""
    p = Path(run_or_file)
    p = p / MODEL_FILE if p.is_dir() else p
    if not p.is_file():
        raise InputError(p, "no trained model here", f"train first ({program} train) and point at its run folder")
    state = load_state(p, fmt, "trained model", f"point at a run folder of {program} train")
    try:
        cfg = config_cls.from_json(state["config"])
        model = build(replace(cfg, run=replace(cfg.run, device="cpu")))
        model.load_state_dict(state["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(p, f"the model file does not fit its network ({type(e).__name__})", "train again") from None
    return model.eval(), cfg


def trained_scenes(run_or_file: Path) -> list[str]:
    """The scenes a finished run trained on, as its ``config.json`` records
    them (``train_scenes``; [] for a bare model file or a run that kept no
    record)."""
    p = Path(run_or_file)
    config = (p if p.is_dir() else p.parent) / "config.json"
    if not config.is_file():
        return []
    data = read_json(config, "training run's options", "train again")
    scenes = data.get("train_scenes", [])
    return [s for s in scenes if isinstance(s, str)] if isinstance(scenes, list) else []
