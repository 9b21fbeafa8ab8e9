"""Quality guards: fits that must keep scoring what they score today.

A turned-cube bug once took the lego from 30.9 to 17.9 dB and only a bench
saw it; these would have failed. Each runs in under a minute on 2 cores,
with every seed fixed (the fits are deterministic run to run)."""

from __future__ import annotations

import numpy as np
import pytest

from perfception.geometry.readers import open_scene
from perfception.geometry.synthetic import ObjectConfig, generate_object
from perfception.radiance.presets import PRESETS, with_overrides
from perfception.radiance.train.fit_job import run_fit

#: held-out PSNR of the guard fit below when it was written (commit of this file), and the slack allowed
OBJECT_PSNR_DB = 28.39
SLACK_DB = 1.5


@pytest.mark.slow
def test_a_small_object_fit_scores_what_it_scored(tmp_path):
    capture = generate_object(tmp_path / "obj", ObjectConfig(seed=4), views=30, width=64, height=64, distance=2.6)
    cfg = with_overrides(
        PRESETS["quick"],
        {"steps": 600, "resolution": 48, "batch_size": 4096, "upsample_steps": (), "holdout": "every:6", "seed": 0},
    )
    m = run_fit(open_scene(capture), tmp_path / "fit", cfg, show_progress=False, lpips_fn=None).metrics
    assert m["test_views"] == 5
    assert m["psnr_mean"] >= OBJECT_PSNR_DB - SLACK_DB, f"held-out PSNR {m['psnr_mean']:.2f} dB, was {OBJECT_PSNR_DB}"


@pytest.mark.slow
def test_the_background_model_beats_a_constant_background_by_3_db(tmp_path):
    """An object in a textured room (every ray hits something): no constant
    colour can stand for what is behind it, the background model can."""
    capture = generate_object(
        tmp_path / "env", ObjectConfig(seed=3, ground=True, environment=True), views=36, width=48, height=36
    )
    base = {"steps": 1200, "resolution": 32, "batch_size": 1024, "holdout": "every:6", "seed": 0, "max_image_side": 48}
    psnr = {}
    for name, background in (
        ("model", {"resolution": 64}),
        ("constant", {"layers": 0, "color": "white", "eval_color": "white"}),
    ):
        cfg = with_overrides(PRESETS["object-quick"], {**base, "background": background})
        psnr[name] = run_fit(open_scene(capture), tmp_path / name, cfg, show_progress=False, lpips_fn=None).metrics[
            "psnr_mean"
        ]
    assert psnr["model"] >= psnr["constant"] + 3.0, psnr
    assert np.isfinite(list(psnr.values())).all()
