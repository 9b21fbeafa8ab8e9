"""apps/fit.py and apps/render.py as a user runs them."""

import json

import cv2
import numpy as np
import pytest

from perfception.geometry.readers import open_scene
from perfception.geometry.readers.nerf import write_transforms
from perfception.radiance.evaluate.metrics import render_camera
from perfception.radiance.formats.scene_file import load_scene
from perfception.run.folder import write_marker
from testkit.data_paths import app_command
from tests.conftest import fit_app, kill_when, run_app

FIT_ARGS = [
    *(
        "--preset quick --steps 40 --resolution 32 --batch-size 2048 --background.color "
        "white --background.eval-color white --holdout every:5 --quiet"
    ).split(),
]


@pytest.fixture(scope="module")
def fitted(object_scene, tmp_path_factory):
    return fit_app(object_scene, tmp_path_factory.mktemp("fit") / "out", *FIT_ARGS)


def test_fit_writes_the_documented_files(fitted):
    names = {p.name for p in fitted.iterdir()}
    assert {"scene.npz", "metrics.json", "config.json", "renders"} <= names and "checkpoint.pt" not in names
    m = json.loads((fitted / "metrics.json").read_text())
    for key in (
        "psnr_mean",
        "ssim_mean",
        "per_view",
        "train_seconds",
        "steps",
        "num_voxels",
        "file_bytes",
        "quantization_loss_db",
    ):
        assert key in m
    assert m["steps"] == 40 and len(m["per_view"]) == 4 and m["file_bytes"] == (fitted / "scene.npz").stat().st_size
    assert abs(m["quantization_loss_db"]) < 0.1
    # LPIPS by default, both networks, per view and averaged (64 px views: large enough)
    assert 0 < m["lpips_mean"] < 1 and 0 < m["lpips_alex_mean"] < 1 and "lpips_note" not in m
    assert m["lpips_mean"] == pytest.approx(np.mean([v["lpips"] for v in m["per_view"]]))
    cfg = json.loads((fitted / "config.json").read_text())
    assert cfg["steps"] == 40 and cfg["grid"]["resolution"] == 32 and cfg["scene"]
    assert len(list((fitted / "renders").glob("test_*.png"))) == 4


def test_render_reproduces_the_fit_renders_from_the_scene_file_alone(fitted, tmp_path):
    run_app("render.py", fitted / "scene.npz", "--out", tmp_path, "--test-views", check=True)
    for strip in (fitted / "renders").glob("test_*.png"):
        mine = cv2.imread(str(tmp_path / strip.name))
        theirs = cv2.imread(str(strip))
        assert mine is not None, strip.name
        np.testing.assert_array_equal(mine, theirs[:, : mine.shape[1]])  # the strip's first panel is the render


def test_render_takes_a_transforms_json(fitted, object_scene, tmp_path):
    cams = open_scene(object_scene).cameras[:2]
    cams = [c.scaled(40, 30) for c in cams]
    write_transforms(tmp_path / "cams.json", cams, ["./views/a", "views/b.jpg"])
    out = tmp_path / "out"
    run_app(
        "render.py",
        fitted / "scene.npz",
        "--out",
        out,
        "--cameras",
        tmp_path / "cams.json",
        "--layers",
        "rgb,depth",
        check=True,
    )
    for name in ("views/a.png", "views/b.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape == (30, 40, 3)
    depth = cv2.imread(str(out / "views/a_depth.png"), -1)
    assert depth.dtype == np.uint16 and depth.max() > 0
    # the pixels are the library's render of those cameras in the data's world frame, to 8-bit rounding
    grid = load_scene(fitted / "scene.npz").grid
    for cam, name in zip(cams, ("views/a.png", "views/b.png")):
        want = render_camera(grid, cam, "white").rgb
        got = cv2.imread(str(out / name))[..., ::-1].astype(np.float32) / 255.0
        assert want.std() > 0.02  # the object is in view
        assert np.abs(got - want).max() <= 0.5 / 255 + 1e-4, name


def test_bad_scene_file_exits_with_a_message(tmp_path):
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    proc = run_app("render.py", tmp_path / "x.npz", "--out", tmp_path / "o")
    assert proc.returncode == 2 and "x.npz" in proc.stderr and proc.stderr.startswith("error:")


def test_fit_refuses_to_overwrite_a_run_in_progress(object_scene, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    write_marker(out, "fit")  # an earlier fit's folder, killed mid-run
    (out / "checkpoint.pt").write_bytes(b"x")
    proc = run_app("fit.py", object_scene, "--out", out, *FIT_ARGS)
    assert proc.returncode == 2 and "--resume" in proc.stderr


@pytest.mark.slow
def test_a_killed_fit_resumes_from_its_checkpoint_and_a_finished_one_is_left_alone(object_scene, tmp_path):
    import torch

    args = [*FIT_ARGS, "--steps", "240", "--checkpoint-every", "20"]
    out = tmp_path / "killed"
    kill_when(
        out / "checkpoint.pt",
        app_command("fit", object_scene, "--out", out, *args),
    )
    step = torch.load(out / "checkpoint.pt", weights_only=True)["step"]
    assert 0 < step < 240 and not (out / "scene.npz").exists()
    run_app("fit.py", object_scene, "--out", out, *args, "--resume", check=True)
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 240 and m["resumed_from"] == [step] and not (out / "checkpoint.pt").exists()
    full = tmp_path / "full"
    run_app("fit.py", object_scene, "--out", full, *args, check=True)
    f = json.loads((full / "metrics.json").read_text())
    assert f["resumed_from"] == [] and m["psnr_mean"] == pytest.approx(f["psnr_mean"], rel=1e-9)  # the same run
    # Resuming a finished fit is a no-op that says so (the dataset builder relies on it).
    before = (out / "scene.npz").stat().st_mtime_ns
    proc = run_app("fit.py", object_scene, "--out", out, *args, "--resume", check=True)
    assert "already complete" in proc.stdout and (out / "scene.npz").stat().st_mtime_ns == before
    proc = run_app("fit.py", object_scene, "--out", out, *FIT_ARGS, "--steps", "250", "--resume")
    assert proc.returncode == 2 and "other options" in proc.stderr
    proc = run_app("fit.py", object_scene, "--out", out, *args)  # without --resume a finished fit is kept, not refitted
    assert proc.returncode == 2 and "finished fit" in proc.stderr and "--resume" in proc.stderr
    assert (out / "scene.npz").stat().st_mtime_ns == before


@pytest.mark.slow  # a fit with two alignment passes
def test_fit_aligns_cameras_and_reports_the_aligned_and_interpolated_scores(jittered_object, tmp_path):
    from perfception.radiance.formats.scene_file import load_scene
    from perfception.radiance.train.camera_alignment import (
        corrections_between,
        drift_correlation,
        interpolated_cameras,
        motion_angle_deg,
    )
    from perfception.radiance.train.views import split_indices

    out = tmp_path / "aligned"
    align = "--steps 60 --align.steps 30 --align.eval --align.interpolate".split()
    proc = run_app("fit.py", jittered_object, "--out", out, *FIT_ARGS, *align, check=True)
    m = json.loads((out / "metrics.json").read_text())
    (entry,) = m["camera_alignment"]
    assert f"{entry['moved']} of {entry['cameras']} training cameras aligned" in proc.stdout
    assert f"aligned to the scene {m['aligned_psnr_mean']:.2f} dB" in proc.stdout
    assert m["aligned_psnr_mean"] >= m["psnr_mean"] and len(m["aligned_per_view"]) == m["test_views"]
    # the scene file keeps the training cameras as aligned, the test cameras as recorded
    stored, cams = load_scene(out / "scene.npz"), open_scene(jittered_object).cameras
    train, test = split_indices(len(cams), "every:5")
    changed = [not np.allclose(c.c2w, cams[i].c2w, atol=1e-6) for c, i in zip(stored.train_cameras, train)]
    assert sum(changed) == entry["moved"] > 0
    for c, i in zip(stored.test_cameras, test):
        np.testing.assert_allclose(c.c2w, cams[i].c2w, atol=1e-6)
    # the held-out cameras took the recorded-to-aligned corrections of their neighbours in capture order
    assert f"interpolated from the aligned training cameras {m['interpolated_psnr_mean']:.2f} dB" in proc.stdout
    moved = interpolated_cameras([cams[i] for i in train], stored.train_cameras, train, [cams[i] for i in test], test)
    turned = [motion_angle_deg(np.linalg.inv(cams[i].c2w) @ c.c2w) for c, i in zip(moved, test)]
    assert max(turned) > 0.1
    drift = m["correction_drift"]
    expected = drift_correlation(corrections_between([cams[i] for i in train], stored.train_cameras))
    assert drift == pytest.approx(expected, abs=1e-4)
    assert f"lag-one correlation {drift['translation_lag1']:.2f} (translation)" in proc.stdout
    np.testing.assert_allclose([v["rotation_deg"] for v in m["interpolated_per_view"]], turned, atol=1e-4)
    # ... and the scene file holds them, and the aligned ones, beside the recorded test cameras
    for c, want in zip(stored.refined_test_cameras["interpolated"], moved):
        np.testing.assert_allclose(c.c2w, want.c2w, atol=1e-9)
    aligned = stored.refined_test_cameras["aligned"]
    np.testing.assert_allclose(
        [motion_angle_deg(np.linalg.inv(cams[i].c2w) @ c.c2w) for c, i in zip(aligned, test)],
        [v["rotation_deg"] for v in m["aligned_per_view"]],
        atol=1e-4,
    )
    # render renders the held-out views at either: the same pixels as a render at those cameras
    from perfception.radiance.evaluate.metrics import render_camera

    shown = tmp_path / "shown"
    run_app("render.py", out / "scene.npz", "--out", shown, "--test-poses", "interpolated", "--quiet", check=True)
    for cam, name in zip(moved, stored.test_names):
        want = np.clip(np.round(render_camera(stored.grid, cam, "white").rgb * 255), 0, 255).astype(np.uint8)
        got = cv2.imread(str(shown / f"test_interpolated_{name.replace('/', '_')}.png"))
        assert got is not None, name
        assert np.abs(got[..., ::-1].astype(int) - want).max() <= 1
    proc = run_app("render.py", out / "scene.npz", "--out", shown, "--train-views", "--test-poses", "aligned")
    assert proc.returncode == 2 and "--test-views" in proc.stderr


def test_render_refuses_test_poses_the_fit_did_not_score(fitted, tmp_path):
    proc = run_app("render.py", fitted / "scene.npz", "--out", tmp_path, "--test-poses", "interpolated")
    assert proc.returncode == 2 and "scene.npz" in proc.stderr and "--align.interpolate" in proc.stderr
    assert not list(tmp_path.iterdir())
