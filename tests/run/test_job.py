"""The run layer's job loop: checkpoints spaced by steps and wall time, the
log, resume and the finished check, on a toy job."""

import json
from dataclasses import dataclass

import pytest

from perfception.errors import InputError
from perfception.options import JsonConfig, positive
from perfception.run.job import Callback, Checkpointer, RunFolder, keep_log_until, run_steps


class Counter:
    """A job whose state is one number: each step adds the step count."""

    def __init__(self):
        self.step, self.total = 0, 0

    def advance(self) -> dict:
        self.step += 1
        self.total += self.step
        return {"step": self.step, "total": self.total}

    def state_dict(self) -> dict:
        return {"step": self.step, "total": self.total}

    def load_state_dict(self, state: dict) -> None:
        self.step, self.total = state["step"], state["total"]


@dataclass(frozen=True)
class ToyConfig(JsonConfig):
    """Attributes:
    steps: how many.
    every: checkpoint interval.
    """

    steps: int = positive(12)
    every: int = positive(2)


@pytest.mark.parametrize(
    "seconds, until, expected",
    [(0.0, 12, [2, 4, 6, 8, 10, 12]), (5.0, 12, [2, 8, 12]), (5.0, 7, [2, 7]), (1e9, 12, [2, 12])],
)
def test_checkpoints_are_spaced_by_steps_and_by_wall_time(tmp_path, seconds, until, expected):
    job = Counter()
    written = []
    folder = RunFolder.open(tmp_path / "run", "test", "toy-checkpoint", "toy run")
    folder.save_checkpoint = lambda j, c: written.append(j.step)
    ticks = Checkpointer(2, seconds, clock=lambda: float(job.step))  # one second a step
    run_steps(job, until, 12, folder, ToyConfig(), ticks, show_progress=False)
    assert written == expected  # the first due one, then none within `seconds`, and the last


def test_a_killed_run_resumes_where_its_checkpoint_was_and_logs_each_step_once(tmp_path):
    cfg = ToyConfig()
    whole = Counter()
    run_steps(whole, 12, 12, show_progress=False)
    folder = RunFolder.open(tmp_path / "run", "test", "toy-checkpoint", "toy run")
    job = Counter()
    run_steps(job, 7, 12, folder, cfg, Checkpointer(2, 0.0), show_progress=False)
    with open(folder.log_file, "a") as f:
        f.write('{"step": 8, "total": 3')  # killed in the middle of a line after the checkpoint at 7
    with pytest.raises(InputError, match="checkpoint"):
        RunFolder.open(tmp_path / "run", "test", "toy-checkpoint", "toy run")  # not without resume
    folder = RunFolder.open(tmp_path / "run", "test", "toy-checkpoint", "toy run", resume=True)
    again = Counter()
    assert folder.resume(again, cfg) and again.step == 7
    run_steps(again, 12, 12, folder, cfg, Checkpointer(2, 0.0), show_progress=False)
    assert again.total == whole.total
    steps = [json.loads(line)["step"] for line in folder.log_file.read_text().splitlines()]
    assert steps == list(range(1, 13))
    with pytest.raises(InputError, match="other options"):
        folder.resume(Counter(), ToyConfig(every=3))


def test_a_finished_run_is_recognised_and_one_of_other_options_is_refused(tmp_path):
    folder = RunFolder.open(tmp_path / "run", "test", "toy-checkpoint", "toy run")
    (folder.path / "result.txt").write_text("done")
    assert not folder.finished(ToyConfig(), ("result.txt",))  # no options written yet
    folder.finish(ToyConfig(), {"extra": 1})
    assert folder.finished(ToyConfig(), ("result.txt",))
    saved = json.loads(folder.config_file.read_text())
    del saved["every"]  # a run written before the option existed: it takes its default
    folder.config_file.write_text(json.dumps(saved))
    assert folder.finished(ToyConfig(), ("result.txt",))
    with pytest.raises(InputError, match="other options"):
        folder.finished(ToyConfig(steps=5), ("result.txt",))
    folder.config_file.write_text(json.dumps({"steps": -3}))
    with pytest.raises(InputError, match="cannot be read"):
        folder.finished(ToyConfig(), ("result.txt",))


def test_keep_log_until_reads_step_or_iteration(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text('{"step": 1}\n{"iteration": 2}\n{"step": 3}\nnot json\n')
    keep_log_until(log, 2)
    assert log.read_text() == '{"step": 1}\n{"iteration": 2}\n'


def test_callbacks_run_before_or_after_their_steps_and_probes_join_the_log(tmp_path):
    job = Counter()
    seen = []
    callbacks = [
        Callback(lambda step: seen.append(("before", step, job.step)), at={0, 3}, before=True),
        Callback(lambda step: {"probe": 10 * step}, every=2),
    ]
    folder = RunFolder.open(tmp_path / "run", "test", "toy-checkpoint", "toy run")
    run_steps(job, 5, 5, folder, ToyConfig(), None, show_progress=False, callbacks=callbacks)
    assert seen == [("before", 0, 0), ("before", 3, 3)]  # before steps 1 and 4 are taken
    log = [json.loads(line) for line in folder.log_file.read_text().splitlines()]
    assert [e.get("probe") for e in log] == [None, 20, None, 40, None]
    assert [e["total"] for e in log] == [1, 3, 6, 10, 15]
