"""The options every long job shares (a fit's, a training run's): how often
it leaves a resume point, its seed and its device. Torch-free."""

from __future__ import annotations

from dataclasses import dataclass

from ..options import JsonConfig, nonnegative, positive


@dataclass(frozen=True)
class RunConfig(JsonConfig):
    """Where and how a run goes, and how often it leaves a resume point.

    Attributes:
        checkpoint_every: steps between checkpoints (resume points).
        checkpoint_seconds: at least this many seconds (wall clock) between
            checkpoints: the next is written at the first multiple of
            ``checkpoint_every`` this long after the last (a run's first one,
            and the one where it stops, always); 0: at every multiple.
        seed: seeds every draw of the run.
        device: ``cpu`` or ``cuda``.
    """

    checkpoint_every: int = positive(100)
    checkpoint_seconds: float = nonnegative(0.0)
    seed: int = nonnegative(0)
    device: str = "cpu"

    def checkpointer(self):
        """The :class:`~perfception.run.job.Checkpointer` these options say."""
        from .job import Checkpointer

        return Checkpointer(self.checkpoint_every, self.checkpoint_seconds)
