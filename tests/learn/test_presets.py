"""The paper's schedules and the projected time a run prints."""

from __future__ import annotations

import itertools
import json

import pytest

from perfception.learn.presets import PAPER, paper_2d_steps
from perfception.learn.training import MEASURED_STEPS, WARMUP_STEPS, ProjectedTime
from tests.conftest import run_app


def test_the_projection_is_the_median_measured_step_after_the_warm_up_times_the_run():
    ticks = itertools.accumulate([0.0, 9.0, 5.0, 4.0, 2.0, 3.0, 2.0, 2.5, 100.0, 1.0, 1.0])  # slow start, a stall
    lines = []
    p = ProjectedTime(0, 1000, lines.append, clock=lambda: next(ticks))
    got = [p(step) for step in range(1, 11)]
    done = WARMUP_STEPS + MEASURED_STEPS
    assert got[: done - 1] == [None] * (done - 1) and got[done:] == [None, None]
    # the measured steps are 2, 3, 2, 2.5, 100: median 2.5 (the warm-up's 9, 5, 4 and the stall do not count)
    assert got[done - 1] == {"projected_seconds": 2500.0, "seconds_per_step": 2.5}
    assert len(lines) == 1 and "1,000 steps x 2.50 s/step" in lines[0] and "0 h 42 min" in lines[0]
    short = ProjectedTime(995, 1000, lines.append, clock=lambda: 0.0)  # 5 steps left: nothing to project
    assert [short(s) for s in range(996, 1001)] == [None] * 5 and len(lines) == 1


def test_the_2d_schedule_is_in_epochs():
    assert paper_2d_steps(6400) == 500 * 100 and paper_2d_steps(6401) == 500 * 101 and paper_2d_steps(3) == 500
    assert PAPER["classify-2d"].warmup == 0.1  # 50 of 500 epochs


@pytest.mark.slow  # ten training steps
def test_segment_train_with_the_paper_preset_keeps_what_is_given_and_projects_its_time(room_scene, tmp_path):
    import shutil

    ds = tmp_path / "clouds"
    ds.mkdir()
    shutil.copy(next(room_scene.glob("*_vh_clean_2.labels.ply")), ds / "room.labels.ply")
    run = tmp_path / "run"
    flags = "--preset paper --steps 10 --batch-size 1 --features RGB --voxel-size 0.1 --split all".split()
    out = run_app("segment.py", "train", ds, "--out", run, *flags, check=True)
    cfg = json.loads((run / "config.json").read_text())["optim"]
    paper = PAPER["segment"]
    assert cfg["steps"] == 10 and cfg["batch_size"] == 1  # given: kept
    assert (cfg["lr"], cfg["momentum"], cfg["weight_decay"], cfg["warmup"]) == (
        paper.lr,
        paper.momentum,
        paper.weight_decay,
        paper.warmup,
    )
    log = [json.loads(x) for x in (run / "train_log.jsonl").read_text().splitlines()]
    projected = [e for e in log if "projected_seconds" in e]
    assert [e["step"] for e in projected] == [WARMUP_STEPS + MEASURED_STEPS]
    assert projected[0]["projected_seconds"] == round(10 * projected[0]["seconds_per_step"], 1)
    assert "projected: 10 steps x" in out.stdout
