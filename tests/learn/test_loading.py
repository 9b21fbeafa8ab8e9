"""Scenes read on demand within a byte budget, and batches made by step in worker processes."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass

import numpy as np
import pytest

from perfception.learn.loading import SceneCache, draw, scene_bytes, step_batches
from tests.conftest import run_app


@dataclass
class Blob:
    name: str
    values: np.ndarray


def _read(log):
    def read(i):
        log.append(i)
        return Blob(str(i), np.zeros(1000, np.float64) + i)  # 8,000 bytes

    return read


def test_the_cache_keeps_what_fits_its_budget_and_drops_the_least_recent():
    log: list = []
    cache = SceneCache(list(range(10)), _read(log), budget_bytes=3 * 8000)
    assert len(cache) == 10 and scene_bytes(cache[0]) == 8000
    for i in (1, 2, 0, 3):  # 0 was used again before 3 came: 1 is the one to go
        assert cache[i].values[0] == i
    assert log == [0, 1, 2, 3] and cache.stats.reads == 4 and cache.stats.hits == 1
    assert cache.stats.held_bytes == 3 * 8000 and cache.stats.peak_bytes == 3 * 8000
    cache[0], cache[1]
    assert log == [0, 1, 2, 3, 1]  # 0 was kept, 1 read again
    tiny = SceneCache(list(range(3)), _read([]), budget_bytes=1)
    tiny[0], tiny[1]
    assert tiny.stats.held_bytes == 8000  # the scene in use is kept, however large


def _make(step):
    return {"step": step, "picks": draw(7, step, 50, 4).tolist()}


@pytest.mark.parametrize("workers", [0, 2])
def test_batches_come_in_step_order_from_the_step_alone(workers):
    got = list(step_batches(_make, 3, 11, workers=workers))
    assert [b["step"] for b in got] == list(range(3, 11))
    assert got == [_make(s) for s in range(3, 11)]  # the same batch whichever process made it
    assert got[0]["picks"] != got[1]["picks"]


@pytest.mark.slow  # two short trainings
def test_a_run_is_the_same_with_workers_and_a_tiny_cache(room_scene, tmp_path):
    ds = tmp_path / "clouds"
    ds.mkdir()
    for name in ("a", "b", "c", "d"):
        shutil.copy(next(room_scene.glob("*_vh_clean_2.labels.ply")), ds / f"{name}.labels.ply")
    flags = "--features RGB --voxel-size 0.2 --steps 4 --batch-size 2 --split all --quiet".split()
    run_app("segment.py", "train", ds, "--out", tmp_path / "plain", *flags, check=True)
    more = "--workers 2 --cache-gb 0.00001".split()  # under one scene: each read again when drawn
    run_app("segment.py", "train", ds, "--out", tmp_path / "workers", *flags, *more, check=True)
    logs = [
        [json.loads(x)["loss"] for x in (tmp_path / r / "train_log.jsonl").read_text().splitlines()]
        for r in ("plain", "workers")
    ]
    assert len(logs[0]) == 4 and logs[1] == pytest.approx(logs[0], rel=1e-6)
