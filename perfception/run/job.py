"""A long job in its run folder: claiming, checkpoints, the log, resume and
the finished check, the same for a fit and for every training run.

A job is anything with ``step`` (steps done), ``advance()`` (one step,
returning its log entry: plain values), ``state_dict()`` and
``load_state_dict(state)``; :func:`run_steps` advances it, logging each step,
running its :class:`Callback` s (what happens beside the steps at given
steps: a fit's upsampling, pruning, camera alignment and probes) and
checkpointing when the :class:`Checkpointer` says. The folder
(:class:`RunFolder`) holds:

* ``checkpoint.pt``: the resume point (a state file, :mod:`.state`), removed
  when the run finishes unless kept;
* ``train_log.jsonl``: one JSON line per step (cut back to the checkpoint's
  step on resume, so each step appears once);
* the run's results, then ``config.json`` (written last, with the results:
  a crash never leaves new options beside old results). A folder with
  ``config.json``, its results and no checkpoint holds a finished run.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from ..errors import InputError, PathLike
from ..io import append_file, read_json, remove_file, write_json_atomic, write_text_atomic
from ..progress import Progress
from .folder import claim, finish, not_ours, remove_ours
from .output import refuse

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
LOG = "train_log.jsonl"


class Job(Protocol):
    """What the run layer drives (a fitter, a trainer)."""

    step: int

    def advance(self) -> dict: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@dataclass(frozen=True)
class Callback:
    """Something :func:`run_steps` does beside the steps (nerfstudio's
    ``TrainingCallback``): ``func(step)`` at the step counts ``at`` and at
    every multiple of ``every`` (0: none), before the step that starts there
    (``before``: upsampling, pruning, camera alignment) or after the step that
    ends there, its dict merged into that step's log entry (a probe)."""

    func: Callable[[int], dict | None]
    at: Collection[int] = ()
    every: int = 0
    before: bool = False

    def due(self, step: int) -> bool:
        return step in self.at or (self.every > 0 and step > 0 and step % self.every == 0)


@dataclass
class Checkpointer:
    """When checkpoints are written: at a multiple of ``every`` steps at least
    ``seconds`` (wall clock) after the last one, and always at the step where
    a run stops; a run's first due multiple is always written. ``clock`` is
    injectable (tests)."""

    every: int
    seconds: float = 0.0
    clock: Callable[[], float] = time.monotonic
    last: float = -math.inf

    def due(self, step: int, until: int) -> bool:
        if step == until:
            return True
        return step % self.every == 0 and self.clock() - self.last >= self.seconds

    def written(self) -> None:
        self.last = self.clock()


@dataclass
class RunFolder:
    """One run's output folder (claimed: see :mod:`.folder`).

    Attributes:
        path: the folder (resolved).
        fmt: the checkpoint's format tag.
        what: the run kind in messages (``"fit"``, ``"training run"``).
    """

    path: Path
    fmt: str
    what: str = "run"

    @classmethod
    def open(
        cls, out: PathLike, program: str, fmt: str, what: str, inputs: Iterable[PathLike | None] = (), resume=False
    ) -> RunFolder:
        """Claim ``out`` for a run; a checkpoint there without ``resume`` is refused."""
        folder = cls(claim(out, program, inputs), fmt, what)
        if folder.checkpoint.exists() and not resume:
            raise InputError(
                folder.checkpoint,
                f"a previous {what}'s checkpoint is in the output folder",
                "set ${resume} to continue it, or choose another output folder",
            )
        return folder

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT

    @property
    def config_file(self) -> Path:
        return self.path / CONFIG

    @property
    def log_file(self) -> Path:
        return self.path / LOG

    # -- checkpoints -------------------------------------------------------
    def save_checkpoint(self, job: Job, config: Any) -> None:
        from .state import save_state

        save_state(self.checkpoint, {**job.state_dict(), "config": config.to_json()}, self.fmt)

    def resume(self, job: Job, config: Any) -> bool:
        """Load the checkpoint into ``job`` when there is one (True). One
        written with other options is refused; the log is cut back to its step."""
        from .state import load_state

        if not self.checkpoint.exists():
            return False
        state = load_state(self.checkpoint, self.fmt, f"{self.what} checkpoint", "delete it to start over")
        try:
            saved = type(config).from_json(state.get("config", {}))
        except InputError:
            saved = None
        if saved is None or saved.to_json() != config.to_json():
            raise InputError(
                self.checkpoint,
                "was written with other options",
                "resume with the same options, or delete the checkpoint to start over",
            )
        job.load_state_dict(state)
        keep_log_until(self.log_file, job.step)
        return True

    # -- results -----------------------------------------------------------
    def finished(self, config: Any, results: Sequence[str]) -> bool:
        """True when the folder holds this run finished with ``config``:
        ``config.json`` and ``results``, and no checkpoint. A finished run of
        other options is refused: continuing would not continue it, and
        starting over would overwrite it."""
        if self.checkpoint.exists() or not self.config_file.is_file():
            return False
        if not all((self.path / r).exists() for r in results):
            return False
        fix = "delete the output folder to run again"
        data = read_json(self.config_file, f"finished {self.what}'s options", fix)
        try:
            saved = type(config).from_json(data)
        except (OSError, ValueError, TypeError) as e:  # JSONDecodeError and ConfigError are ValueErrors
            raise InputError(
                self.config_file,
                f"a finished {self.what}'s options cannot be read ({type(e).__name__})",
                "delete the output folder to run again",
            ) from None
        if saved.to_json() != config.to_json():
            raise InputError(
                self.config_file,
                f"the finished {self.what} in this folder was made with other options",
                "write to another output folder, or delete this one to run again",
            )
        return True

    def finish(self, config: Any, extra: dict | None = None, keep_checkpoint: bool = False) -> None:
        """After the results: ``config.json`` (the options, and ``extra``),
        then the checkpoint removed (unless kept)."""
        write_json_atomic(self.config_file, {**config.to_json(), **(extra or {})})
        if not keep_checkpoint:
            remove_file(self.checkpoint)
        finish(self.path)

    def begin(self, config: Any, results: Sequence[str], resume: bool, leftovers: Sequence[str] = ()) -> bool:
        """Start (or continue) a run of ``config`` here. True when the folder
        already holds it finished (only with ``resume``: nothing to run).
        Without ``resume`` a finished run is refused (never overwritten), as
        is one of other options either way; a new run first removes what an
        unfinished earlier one left (``results`` and ``leftovers``), so the
        folder never mixes two runs."""
        if self.finished(config, results):
            if not resume:
                raise InputError(
                    self.config_file,
                    f"the output folder holds a finished {self.what} of these options",
                    "set ${resume} to keep it (nothing is run again), or delete the folder to run again",
                )
            return True
        if not (resume and self.checkpoint.exists()):
            self.forget_results((*results, *leftovers))
        return False

    def forget_results(self, results: Sequence[str]) -> None:
        """Remove a previous finished run's results and options before a new
        run starts in their place (so the folder never mixes the two). Only
        what perfception wrote is removed: a file of someone else's among them
        is refused in one line naming it, before anything is removed."""
        names = (CONFIG, LOG, *results)
        left = [p for name in names for p in not_ours(self.path / name)]  # every refusal before a removal
        if left:
            refuse(left)
        for name in names:
            remove_ours(self.path / name)


def run_steps(
    job: Job,
    until: int,
    total: int,
    folder: RunFolder | None = None,
    config: Any = None,
    checkpointer: Checkpointer | None = None,
    *,
    desc: str = "run",
    show_progress: bool = True,
    postfix: Callable[[dict], str] | None = None,
    on_checkpoint: Callable[[float], None] | None = None,
    callbacks: Sequence[Callback] = (),
) -> None:
    """Advance ``job`` to step ``until`` (of ``total``), running the
    ``callbacks`` due around each step: each step's entry goes to the folder's
    log, a checkpoint is written when ``checkpointer`` says (``on_checkpoint``
    gets the seconds it took)."""
    before = [c for c in callbacks if c.before]
    after = [c for c in callbacks if not c.before]
    bar = Progress(total, desc, enabled=show_progress, initial=job.step, log_every=5.0)
    log_ctx = append_file(folder.log_file) if folder is not None else None
    log = log_ctx.__enter__() if log_ctx is not None else None
    try:
        while job.step < until:
            for c in before:
                if c.due(job.step):
                    c.func(job.step)
            entry = job.advance()
            for c in after:
                if c.due(job.step):
                    entry.update(c.func(job.step) or {})
            bar.update(postfix=postfix(entry) if postfix else "")
            if log is not None:
                log.write(json.dumps(entry, allow_nan=False) + "\n")
                log.flush()
            if folder is not None and checkpointer is not None and checkpointer.due(job.step, until):
                start = time.perf_counter()
                folder.save_checkpoint(job, config)
                checkpointer.written()
                if on_checkpoint is not None:
                    on_checkpoint(time.perf_counter() - start)
    finally:
        bar.close()
        if log_ctx is not None:
            log_ctx.__exit__(None, None, None)


def keep_log_until(path: Path, step: int) -> None:
    """Keep the log lines up to ``step`` (each entry's ``step``, or
    ``iteration``): a run killed after it logged later steps (or in the middle
    of a line) repeats them on resume, and each step must appear once."""
    path = Path(path)
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and entry.get("step", entry.get("iteration", step + 1)) <= step:
            kept.append(line)
    write_text_atomic(path, "".join(k + "\n" for k in kept))
