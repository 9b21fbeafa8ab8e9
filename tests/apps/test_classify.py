"""apps/classify.py on a tiny built object dataset: train, resume after a kill, eval, predict, errors."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from perfception.dataset import DatasetLayout, SceneEntry, StatusLog, StatusRecord, build_scene
from perfception.dataset.index import write_index
from perfception.geometry.readers import SourceConfig
from perfception.geometry.synthetic import ObjectConfig, generate_object
from testkit.data_paths import REPO, app_command

from ..conftest import kill_when, run_app
from ..dataset.conftest import tiny_config

FAMILIES = ("table", "snowman", "tower")


@pytest.fixture(scope="module")
def object_dataset(tmp_path_factory):
    """3 classes x 3 objects, fitted in seconds, with 3 random-pose renders each."""
    root = tmp_path_factory.mktemp("cls")
    ds = root / "dataset"
    layout = DatasetLayout(ds)
    entries = []
    for k, fam in enumerate(FAMILIES):
        for i in range(3):
            sid = f"{fam}{i}"
            cap = generate_object(
                root / sid, ObjectConfig(seed=10 * k + i, family=fam), views=40, width=48, height=48, distance=2.6
            )
            e = SceneEntry(sid, "nerf", SourceConfig(cap), label=fam)
            out = build_scene(e, ds, tiny_config())
            assert out.state == "done", out.reason
            StatusLog(layout.status).append(StatusRecord(sid, out.state, out.reason, out.seconds, out.metrics))
            entries.append(e)
    write_index(layout, entries, {})
    return ds


@pytest.mark.slow
def test_splits_are_written_once_and_3d_training_resumes_after_a_kill(object_dataset, tmp_path):
    run = tmp_path / "run"
    flags = "--task 3d --features SH+D --stride 2 --steps 12 --batch-size 2 --checkpoint-every 2".split()
    cmd = app_command("classify", "train", object_dataset, "--out", run, *flags)
    kill_when(run / "checkpoint.pt", cmd)
    splits = json.loads((object_dataset / "splits.json").read_text())["splits"]
    assert [len(splits[s]) for s in ("train", "val", "test")] == [3, 3, 3]  # 1/1/1 per class
    run_app("classify.py", *cmd[2:], "--resume", check=True)
    log = [json.loads(x)["step"] for x in (run / "train_log.jsonl").read_text().splitlines()]
    assert log == list(range(1, 13))  # every iteration once, none lost
    import torch

    assert torch.load(run / "model.pt", weights_only=True)["step"] == 12
    m = json.loads((run / "metrics.json").read_text())
    assert m["count"] == 3 and set(m["per_class"]) == set(FAMILIES) and len(m["confusion"]) == 3
    assert (run / "confusion.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((run / "splits.json").read_text())["splits"] == splits

    proc = run_app("classify.py", "explain", run, object_dataset / "scenes" / "table0", "--out", tmp_path / "cam")
    assert proc.returncode == 2 and "3d run" in proc.stderr and not (tmp_path / "cam").exists()
    pred = run_app(
        "classify.py", "predict", run, object_dataset / "scenes" / "table0", "--out", tmp_path / "p.json", check=True
    )
    top = json.loads((tmp_path / "p.json").read_text())["predictions"][0]["top5"]
    assert len(top) == 3 and abs(sum(t["score"] for t in top) - 1) < 1e-5 and "prediction" in pred.stdout


@pytest.mark.slow
def test_2d_training_on_renders_evaluates_on_renders_and_photos(object_dataset, tmp_path):
    run = tmp_path / "run2d"
    flags = "--task 2d --steps 3 --batch-size 4 --image-size 32 --bg-aug 0.5 --quiet".split()
    run_app("classify.py", "train", object_dataset, "--out", run, *flags, check=True)
    m = json.loads((run / "metrics.json").read_text())
    assert m["count"] == 9 and m["source"] == "renders" and m["split"] == "val"  # 3 val scenes x 3 renders
    run_app("classify.py", "eval", run, object_dataset, "--on", "photos", "--split", "test", "--quiet", check=True)
    photos = json.loads((run / "metrics_test_photos.json").read_text())
    assert photos["count"] == 3 * 40 and photos["source"] == "photos" and photos["split"] == "test"
    # the scenes it trained on are not scored unless asked
    proc = run_app("classify.py", "eval", run, object_dataset, "--split", "train", "--quiet")
    assert proc.returncode == 2 and "trained on 3 of the scenes in the train split" in proc.stderr
    assert not (run / "metrics_train_renders.json").exists()
    every = "--split train --allow-training-scenes --quiet".split()
    run_app("classify.py", "eval", run, object_dataset, *every, check=True)
    out = tmp_path / "img.json"
    poses = object_dataset / "scenes" / "tower1" / "poses"
    run_app("classify.py", "predict", run, poses, "--out", out, check=True)
    assert len(json.loads(out.read_text())["predictions"]) == 3
    # GradCAM++ over the same renders: a heat map per image, at the network's input size
    cams = tmp_path / "cams"
    run_app("classify.py", "explain", run, poses, "--out", cams, check=True)
    summary = json.loads((cams / "explain.json").read_text())["maps"]
    predicted = [p["top5"][0]["class"] for p in json.loads(out.read_text())["predictions"]]
    assert [m["class"] for m in summary] == predicted  # the map is of the class predict names
    for m in summary:
        stem = Path(m["image"]).stem
        heat = np.load(cams / f"{stem}_cam.npz")["heat"]
        assert heat.shape == (32, 32) and heat.min() >= 0 and heat.max() == pytest.approx(1.0)
        assert (cams / f"{stem}_cam.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow  # builds a dataset of fitted objects (about 100 s)
def test_clear_errors_for_missing_labels_small_classes_and_missing_renders(object_dataset, tmp_path):
    plain = tmp_path / "plain"
    for sid in ("table0", "table1", "snowman0", "snowman1", "snowman2", "table2"):
        (plain / sid).mkdir(parents=True)
        shutil.copy2(object_dataset / "scenes" / sid / "scene.npz", plain / sid / "scene.npz")
    before = _digests(plain)
    proc = run_app("classify.py", "train", plain, "--out", tmp_path / "r1", "--steps", "2")
    assert proc.returncode == 2 and "have no label" in proc.stderr and "labels.csv" in proc.stderr
    (plain / "labels.csv").write_text(
        "scene,label\ntable0,table\ntable1,table\nsnowman0,s\nsnowman1,s\nsnowman2,s\ntable2,x\n"
    )
    proc = run_app("classify.py", "train", plain, "--out", tmp_path / "r2", "--steps", "2")
    assert proc.returncode == 2 and "class 'table' has 2 scene(s)" in proc.stderr
    (plain / "labels.csv").write_text("scene,label\ntable0,t\ntable1,t\ntable2,t\nsnowman0,s\nsnowman1,s\nsnowman2,s\n")
    proc = run_app("classify.py", "train", plain, "--out", tmp_path / "r3", "--task", "2d", "--steps", "2")
    assert proc.returncode == 2 and "no random-pose renders" in proc.stderr
    proc = run_app("classify.py", "train", plain, "--out", tmp_path / "r4", "--min-density", "1e9", "--steps", "2")
    assert proc.returncode == 2 and "no voxels to classify" in proc.stderr
    # nothing was written over the inputs (the scene files; labels.csv is the test's own), and the
    # refused runs' splits.json, made before each refusal, is the only file added
    after = _digests(plain)
    assert {k: v for k, v in after.items() if k != "labels.csv"} == {
        k: v for k, v in before.items() if k != "labels.csv"
    } | ({"splits.json": after["splits.json"]} if "splits.json" in after else {})


def _digests(root) -> dict:
    """Every file under ``root`` and the SHA-256 of its bytes."""
    import hashlib

    return {
        str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(root.rglob("*"))
        if f.is_file()
    }


@pytest.mark.slow  # three trainings, two of them under torchrun
@pytest.mark.parametrize("task", ["3d", "2d"])
def test_two_ranks_train_as_one_process_on_the_global_batch(object_dataset, tmp_path, task):
    import subprocess
    import sys

    import torch

    flags = f"--task {task} --steps 2 --batch-size 4 --dtype float64 --quiet".split()
    # 2d at 64 px: at 32 px layer4 is 1 x 1, and its batch norm over 4 values can sit at a degenerate point
    # (the downsample's input equal across the batch) where only rounding noise carries a gradient
    flags += "--features SH+D --stride 2".split() if task == "3d" else "--image-size 64 --bg-aug 0.5".split()
    run_app("classify.py", "train", object_dataset, "--out", tmp_path / "one", *flags, check=True)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    cmd += [str(REPO / "apps" / "classify.py"), "train", str(object_dataset), "--out", str(tmp_path / "two"), *flags]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    one = torch.load(tmp_path / "one" / "model.pt", weights_only=True)["model"]
    two = torch.load(tmp_path / "two" / "model.pt", weights_only=True)["model"]
    for k in one:
        torch.testing.assert_close(two[k], one[k], rtol=0, atol=1e-6, msg=k)
    logs = [
        [json.loads(x)["loss"] for x in (tmp_path / r / "train_log.jsonl").read_text().splitlines()]
        for r in ("one", "two")
    ]
    assert logs[1] == pytest.approx(logs[0], rel=1e-9) and len(logs[0]) == 2
