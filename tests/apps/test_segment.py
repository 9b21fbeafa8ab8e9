"""apps/segment.py end to end on a tiny generated room, and its bad inputs."""

import json
import shutil

import numpy as np
import pytest
import torch

from perfception.geometry.classes import SCANNET20_NAMES
from perfception.geometry.ply import read_ply, write_labelled_ply
from perfception.learn.segmentation.metrics import confusion
from testkit.data_paths import app_command
from tests.conftest import kill_when, run_app


@pytest.fixture(scope="module")
def fitted_room(room_scene, tmp_path_factory):
    """The session room, initialised from depth and fitted briefly, as a one-scene dataset."""
    root = tmp_path_factory.mktemp("seg")
    flags = "--image-size native --grid-resolution 48 --quiet".split()
    run_app("init_from_depth.py", room_scene, "--out", root / "init", *flags, check=True)
    scene_dir = root / "dataset" / "room"
    flags = "--preset quick --steps 30 --resolution 48 --quiet".split()
    run_app("fit.py", room_scene, "--out", scene_dir, "--init", root / "init" / "grid.npz", *flags, check=True)
    ply = next(room_scene.glob("*_vh_clean_2.labels.ply"))
    return root, scene_dir, ply


@pytest.mark.slow  # a training and three programs
def test_label_train_eval_predict(fitted_room, tmp_path):
    root, scene_dir, ply = fitted_room
    out = run_app("segment.py", "label", scene_dir / "scene.npz", ply, check=True)
    assert "labelled within 5 cm" in out.stdout
    labels = np.load(scene_dir / "labels.npz")["labels"]
    assert (labels != 255).mean() > 0.5
    run = tmp_path / "run"
    flags = "--steps 3 --batch-size 1 --features SH+D --split all --quiet".split()  # one scene: no split
    out = run_app("segment.py", "train", root / "dataset", "--out", run, *flags, check=True)
    assert "M parameters" in out.stdout
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["features"] == "SH+D" and cfg["optim"]["steps"] == 3
    assert cfg["optim"]["lr"] == 0.1 and cfg["optim"]["momentum"] == 0.9 and cfg["optim"]["weight_decay"] == 1e-4
    assert (run / "model.pt").exists() and len((run / "train_log.jsonl").read_text().splitlines()) == 3
    run_app("segment.py", "eval", run, root / "dataset", "--split", "all", "--allow-training-scenes", check=True)
    m = json.loads((run / "metrics.json").read_text())
    assert {"miou", "macc", "per_class", "confusion", "classes_present"} <= set(m)
    cm = np.asarray(m["confusion"])
    assert cm.shape == (20, 20) and cm.sum() == (labels != 255).sum()  # every labelled voxel, once
    tp, gt, pr = np.diag(cm), cm.sum(1), cm.sum(0)
    present = gt > 0
    assert m["miou"] == pytest.approx(float(np.mean(tp[present] / (gt + pr - tp)[present])))
    assert m["classes_present"] == [SCANNET20_NAMES[i] for i in np.nonzero(present)[0]]
    pred = tmp_path / "pred"
    run_app("segment.py", "predict", run, scene_dir / "scene.npz", "--out", pred, check=True)
    p = read_ply(pred / "prediction.ply")
    assert len(p.points) == len(labels) and p.labels is not None and p.colors is not None
    arr = np.load(pred / "prediction.npz")
    assert arr["labels"].shape == labels.shape
    # predict and eval run the same model on the same voxels: the same confusion.
    np.testing.assert_array_equal(confusion(arr["labels"], labels, 20), cm)


@pytest.mark.slow
def test_training_resumes_from_its_checkpoint(fitted_room, tmp_path):
    root, scene_dir, ply = fitted_room
    if not (scene_dir / "labels.npz").exists():
        run_app("segment.py", "label", scene_dir / "scene.npz", ply, check=True)
    args = "--steps 4 --batch-size 1 --features D --checkpoint-every 2 --split all --quiet".split()
    run_app("segment.py", "train", root / "dataset", "--out", tmp_path / "a", *args, check=True)
    proc = run_app("segment.py", "train", root / "dataset", "--out", tmp_path / "a", *args)
    assert proc.returncode == 2 and "--resume" in proc.stderr
    proc = run_app("segment.py", "train", root / "dataset", "--out", tmp_path / "a", *args, "--resume", check=True)
    assert len((tmp_path / "a" / "train_log.jsonl").read_text().splitlines()) == 4  # nothing left to do


@pytest.mark.slow
def test_training_killed_part_way_resumes_to_the_same_run(fitted_room, tmp_path):
    root, scene_dir, ply = fitted_room
    if not (scene_dir / "labels.npz").exists():
        run_app("segment.py", "label", scene_dir / "scene.npz", ply, check=True)
    args = [
        "train",
        str(root / "dataset"),
        *"--steps 8 --batch-size 1 --features D --checkpoint-every 3 --split all --quiet".split(),
    ]
    killed = tmp_path / "killed"
    kill_when(killed / "checkpoint.pt", app_command("segment", *args, "--out", killed))
    resumed_at = torch.load(killed / "checkpoint.pt", weights_only=True)["step"]
    assert 0 < resumed_at < 8 and not (killed / "model.pt").exists()
    run_app("segment.py", *args, "--out", killed, "--resume", check=True)
    run_app("segment.py", *args, "--out", tmp_path / "whole", check=True)
    log = [json.loads(x) for x in (killed / "train_log.jsonl").read_text().splitlines()]
    whole = [json.loads(x) for x in (tmp_path / "whole" / "train_log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in log] == list(range(1, 9))  # each iteration once
    assert [e["loss"] for e in log] == pytest.approx([e["loss"] for e in whole], rel=1e-5)
    assert torch.load(killed / "model.pt", weights_only=True)["step"] == 8


def test_a_cloud_in_another_frame_is_refused(fitted_room, tmp_path):
    root, scene_dir, ply = fitted_room
    d = read_ply(ply)
    moved = tmp_path / "moved.labels.ply"
    write_labelled_ply(moved, d.points + np.array([100.0, 0, 0]), d.colors, d.labels, d.faces)
    proc = run_app("segment.py", "label", scene_dir / "scene.npz", moved)
    assert proc.returncode == 2 and "does not overlap" in proc.stderr and "moved.labels.ply" in proc.stderr
    far = tmp_path / "far.labels.ply"
    write_labelled_ply(far, d.points * 1000.0, d.colors, d.labels, d.faces)  # millimetres, not metres
    proc = run_app("segment.py", "label", scene_dir / "scene.npz", far)
    # the boxes overlap (the scaled cloud's holds the scene's) but no surface is within 5 cm
    assert (
        proc.returncode == 2 and "within reach of a labelled point" in proc.stderr and "far.labels.ply" in proc.stderr
    )


def test_class_table_mismatch_and_empty_scenes_are_refused(tmp_path):
    ds = tmp_path / "ds"
    ds.mkdir()
    rng = np.random.default_rng(0)
    np.savez(
        ds / "a_labels.npz",
        points=rng.uniform(0, 2, (500, 3)),
        labels=rng.integers(0, 2, 500),
        class_names=np.array(["chair", "table"]),
    )
    one = "--features none --steps 1 --split all --quiet".split()
    proc = run_app("segment.py", "train", ds, "--out", tmp_path / "r", *one)
    assert proc.returncode == 2 and "class table" in proc.stderr and "a_labels.npz" in proc.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    write_labelled_ply(empty / "e.labels.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0))
    proc = run_app("segment.py", "train", empty, "--out", tmp_path / "r2", *one)
    assert proc.returncode == 2 and "e.labels.ply" in proc.stderr and "no points" in proc.stderr
    proc = run_app("segment.py", "train", tmp_path / "nothing", "--out", tmp_path / "r3", "--quiet")
    assert proc.returncode == 2 and "missing" in proc.stderr


def test_point_cloud_datasets_train_with_rgb(room_scene, tmp_path):
    ds = tmp_path / "clouds"
    ds.mkdir()
    shutil.copy(next(room_scene.glob("*_vh_clean_2.labels.ply")), ds / "room.labels.ply")
    flags = "--features RGB --voxel-size 0.1 --steps 2 --batch-size 1 --split all --quiet".split()
    run_app("segment.py", "train", ds, "--out", tmp_path / "r", *flags, check=True)
    proc = run_app(
        "segment.py", "train", ds, "--out", tmp_path / "r2", *"--features SH+D --steps 1 --split all".split()
    )
    assert proc.returncode == 2 and "Plenoxel" in proc.stderr


def test_train_and_eval_take_their_splits_and_eval_refuses_the_training_scenes(room_scene, tmp_path):
    ds = tmp_path / "clouds"
    ds.mkdir()
    for name in ("a", "b", "c"):
        shutil.copy(next(room_scene.glob("*_vh_clean_2.labels.ply")), ds / f"{name}.labels.ply")
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": ["a"], "val": ["b"], "test": ["c"]}))
    run = tmp_path / "run"
    flags = "--features RGB --voxel-size 0.2 --steps 1 --batch-size 1 --quiet --split-file".split()
    out = run_app("segment.py", "train", ds, "--out", run, *flags, split_file, check=True)
    assert "1 scenes of the train split (split file" in out.stdout
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train_scenes"] == ["a"] and cfg["splits"]["splits"]["val"] == ["b"]
    out = run_app("segment.py", "eval", run, ds, "--split-file", split_file, "--quiet", check=True)
    assert out.stdout.startswith("val split, 1 scenes")
    assert json.loads((run / "metrics.json").read_text())["split"] == "val"
    (run / "metrics.json").unlink()
    proc = run_app("segment.py", "eval", run, ds, "--split-file", split_file, "--split", "train", "--quiet")
    assert proc.returncode == 2 and "trained on 1 of the scenes in the train split (a)" in proc.stderr
    assert "--allow-training-scenes" in proc.stderr and not (run / "metrics.json").exists()
    # a split file that moved a training scene into val is caught the same way
    moved = tmp_path / "moved.json"
    moved.write_text(json.dumps({"train": ["b"], "val": ["a", "c"]}))
    proc = run_app("segment.py", "eval", run, ds, "--split-file", moved, "--quiet")
    assert proc.returncode == 2 and "in the val split (a)" in proc.stderr
    every = "--split all --allow-training-scenes --quiet".split()
    run_app("segment.py", "eval", run, ds, "--split-file", split_file, *every, check=True)
    # without a split file the three scenes are split by the seed, one in each
    out = run_app("segment.py", "train", ds, "--out", tmp_path / "seeded", *flags[:-1], check=True)
    assert "1 scenes of the train split (a seeded 80/10/10 split" in out.stdout
