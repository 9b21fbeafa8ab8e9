"""Fitting on a tiny synthetic scene: it learns, and a resumed run is the same run."""

import numpy as np
import pytest
import torch

from perfception.geometry.readers import open_scene
from perfception.radiance.evaluate.metrics import psnr, render_camera
from perfception.radiance.grid.initialization import initial_grid, object_normalization
from perfception.radiance.presets import preset, with_overrides
from perfception.radiance.train.fit_job import run_fit
from perfception.radiance.train.fitter import Fitter
from perfception.radiance.train.views import ViewSet, split_indices

TINY = dict(
    resolution=32,
    steps=60,
    batch_size=2048,
    background={"color": "white", "eval_color": "white"},
    holdout="every:5",
    checkpoint_every=20,
)


def test_object_cube_is_centred_on_what_the_cameras_look_at(object_scene):
    cams = open_scene(object_scene).cameras
    norm = object_normalization(cams)
    assert np.linalg.norm(norm.center) < 0.1  # the generator's object sits at the origin
    assert 1.0 < norm.radius < 2.5


def test_holdout_splits():
    assert split_indices(10, "every:5") == ([1, 2, 3, 4, 6, 7, 8, 9], [0, 5])
    assert split_indices(10, "evenly:3") == ([1, 2, 3, 5, 6, 7, 8], [0, 4, 9])  # linspace 0, 4.5, 9; 4.5 rounds to even
    assert split_indices(4, "split", ["train", "test", "train", "val"]) == ([0, 2], [1, 3])


def test_psnr_rises_well_above_the_start(object_scene, backend):
    torch.manual_seed(0)
    scene = open_scene(object_scene)
    cfg = preset(
        "quick",
        **{
            **TINY,
            "backend": backend,
            "steps": 60 if backend == "kernel" else 20,
            "batch_size": 2048 if backend == "kernel" else 1024,
        },
    )
    views = ViewSet.from_scene(scene, list(range(1, 20)))
    held_out = ViewSet.from_scene(scene, [0])  # frame 0 is no training view: the rise is the fit's, not memory
    grid = initial_grid(views.cameras, cfg.grid.resolution, "dense", None)
    fitter = Fitter(cfg, views, grid)
    gt = held_out.target(0, [1.0, 1.0, 1.0])
    before = psnr(render_camera(fitter.grid, held_out.cameras[0], "white", backend).rgb, gt)
    fitter.run(show_progress=False)
    after = psnr(render_camera(fitter.grid, held_out.cameras[0], "white", backend).rgb, gt)
    assert after > before + 4.0, (before, after)


@pytest.mark.slow
def test_resume_continues_the_same_run(object_scene, tmp_path):
    scene = open_scene(object_scene)
    cfg = preset("quick", **TINY)
    full = run_fit(scene, tmp_path / "full", cfg, show_progress=False)
    assert (
        run_fit(scene, tmp_path / "split", cfg, show_progress=False, stop_after=20) is None
    )  # "crashed" after 20 steps
    assert (tmp_path / "split" / "checkpoint.pt").exists() and not (tmp_path / "split" / "scene.npz").exists()
    resumed = run_fit(scene, tmp_path / "split", cfg, resume=True, show_progress=False)
    a, b = full.fitter.grid, resumed.fitter.grid
    assert torch.equal(a.coords, b.coords)
    torch.testing.assert_close(a.density, b.density, rtol=0, atol=0)
    torch.testing.assert_close(a.sh, b.sh, rtol=0, atol=0)
    assert resumed.metrics["psnr_mean"] == pytest.approx(full.metrics["psnr_mean"])
    assert not (tmp_path / "split" / "checkpoint.pt").exists()  # removed once complete


def test_a_leftover_checkpoint_is_not_silently_overwritten(object_scene, tmp_path):
    from perfception.errors import InputError

    scene = open_scene(object_scene)
    cfg = preset("quick", **TINY)
    run_fit(scene, tmp_path / "x", cfg, show_progress=False, stop_after=20)
    with pytest.raises(InputError, match="checkpoint"):
        run_fit(scene, tmp_path / "x", cfg, show_progress=False)
    other = with_overrides(cfg, {"lambda_tv_sh": 0.1})
    with pytest.raises(InputError, match="other options"):
        run_fit(scene, tmp_path / "x", other, resume=True, show_progress=False)


def test_a_fit_reports_the_time_its_checkpoints_took(object_scene, tmp_path, monkeypatch):
    import time

    import perfception.run.state as state

    saved = state.save_state
    writes = []

    def slow_save(*args, **kw):  # each checkpoint takes at least 0.2 s more than its write
        writes.append(1)
        time.sleep(0.2)
        return saved(*args, **kw)

    monkeypatch.setattr(state, "save_state", slow_save)
    cfg = preset("quick", **{**TINY, "steps": 4, "batch_size": 256, "checkpoint_every": 2, "checkpoint_seconds": 0.0})
    result = run_fit(open_scene(object_scene), tmp_path / "fit", cfg, show_progress=False, keep_checkpoint=True)
    assert (tmp_path / "fit" / "checkpoint.pt").is_file()  # kept, as asked
    seconds = result.metrics["phase_seconds"]
    assert len(writes) == 2  # steps 2 and 4
    assert 0.4 <= seconds["checkpoint"] < 0.4 + 5.0  # both writes counted as checkpoint time


def test_checkpoint_seconds_must_not_be_negative():
    from perfception.options import ConfigError

    with pytest.raises(ConfigError, match="checkpoint_seconds"):
        preset("quick", checkpoint_seconds=-1.0)


def test_a_finished_fit_is_recognised_and_an_option_newer_than_it_takes_its_default(object_scene, tmp_path):
    import json

    from perfception.errors import InputError
    from perfception.radiance.train.fit_job import completed_fit

    cfg = preset("quick", **{**TINY, "steps": 20})
    out = tmp_path / "done"
    run_fit(open_scene(object_scene), out, cfg, show_progress=False)
    assert completed_fit(out, cfg).already_complete
    saved = json.loads((out / "config.json").read_text())
    del saved["run"]["checkpoint_seconds"]  # as a fit written before the option existed
    (out / "config.json").write_text(json.dumps(saved))
    assert completed_fit(out, cfg).already_complete
    with pytest.raises(InputError, match="other options"):
        completed_fit(out, with_overrides(cfg, {"checkpoint_seconds": 5.0}))
    (out / "config.json").write_text(json.dumps({**saved, "steps": -3}))
    with pytest.raises(InputError, match="cannot be read"):
        completed_fit(out, cfg)


def test_events_are_scheduled_by_step_and_eval_every_probes_a_held_out_view(object_scene, tmp_path):
    import json

    from perfception.radiance.train.fitter import event_schedule

    cfg = preset("quick", **{**TINY, "steps": 20, "upsample_steps": (10,), "prune_steps": (10, 15), "eval_every": 5})
    assert event_schedule(cfg) == {10: ("upsample", "prune"), 15: ("prune",)}
    result = run_fit(open_scene(object_scene), tmp_path / "fit", cfg, show_progress=False)
    log = [json.loads(line) for line in (tmp_path / "fit" / "train_log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log] == list(range(1, 21))
    probed = [e for e in log if "test_psnr" in e]
    assert [e["step"] for e in probed] == [5, 10, 15, 20] and all(8 < e["test_psnr"] < 60 for e in probed)
    # the probe is the fit's held-out view at the grid of that step: it rises as the fit goes on
    assert probed[-1]["test_psnr"] > probed[0]["test_psnr"] + 1.0, probed
    assert log[9]["voxels"] == cfg.grid.resolution**3 != log[10]["voxels"]  # the dense cube, then upsampled and pruned
    assert result.metrics["resolution"] == 2 * cfg.grid.resolution
