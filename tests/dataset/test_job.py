"""One scene's conversion: complete folders, the gate, defects, the lock."""

import fcntl
import os

import numpy as np
import pytest

from perfception.dataset import SceneEntry, build_scene
from perfception.dataset.job import SceneBusy
from perfception.geometry.readers import SourceConfig
from perfception.radiance.formats.scene_file import load_scene

from .conftest import tiny_config


@pytest.mark.slow
def test_a_room_becomes_a_complete_scene_folder_with_voxel_labels(room_scene, tmp_path):
    out = build_scene(SceneEntry("room", "scannet", SourceConfig(room_scene)), tmp_path, tiny_config())
    assert out.state == "done", out.reason
    folder = tmp_path / "scenes" / "room"
    names = {p.name for p in folder.iterdir()}
    assert {
        "scene.npz",
        "metrics.json",
        "config.json",
        "build.json",
        "labels.npz",
        "init_summary.json",
        "renders",
    } <= names
    scene = load_scene(folder / "scene.npz")
    labels = np.load(folder / "labels.npz")["labels"]
    assert labels.shape == (scene.grid.num_voxels,)
    assert out.metrics["psnr"] > 10 and out.metrics["frames_usable"] == 24
    assert out.metrics["scene_bytes"] == (folder / "scene.npz").stat().st_size
    assert 0 < out.metrics["scene_bytes"] < out.metrics["source_bytes"]
    assert not (tmp_path / "work" / "room").exists()  # the work folder goes once the scene is done


@pytest.mark.slow  # a whole scene's conversion
def test_an_object_gets_random_pose_layers(small_object, tmp_path):
    out = build_scene(SceneEntry("toy", "nerf", SourceConfig(small_object), label="toy"), tmp_path, tiny_config())
    assert out.state == "done", out.reason
    poses = tmp_path / "scenes" / "toy" / "poses"
    for layer in ("", "_fg", "_bg", "_mask"):
        assert (poses / f"random_0002{layer}.png").is_file()
    assert (poses / "transforms.json").is_file() and out.metrics["random_poses"] == 3


@pytest.mark.slow
def test_the_gate_rejects_a_fit_below_the_threshold_and_writes_no_scene(small_object, tmp_path):
    out = build_scene(SceneEntry("toy", "nerf", SourceConfig(small_object)), tmp_path, tiny_config(min_psnr=99.0))
    assert out.state == "rejected"
    assert "below the gate's 99 dB" in out.reason and out.metrics["psnr"] < 99
    assert not (tmp_path / "scenes" / "toy").exists()


def test_too_few_usable_frames_is_defective_with_the_count(small_object, tmp_path):
    out = build_scene(SceneEntry("toy", "nerf", SourceConfig(small_object)), tmp_path, tiny_config(min_frames=100))
    assert out.state == "defective" and "40 usable frames, fewer than 100" in out.reason


def test_a_capture_the_reader_refuses_is_defective_with_the_readers_reason(tmp_path):
    bad = tmp_path / "capture"
    bad.mkdir()
    (bad / "transforms.json").write_text("{not json")
    out = build_scene(SceneEntry("bad", "nerf", SourceConfig(bad)), tmp_path / "ds", tiny_config())
    assert out.state == "defective" and "transforms.json" in out.reason


@pytest.mark.slow
def test_a_failure_while_assembling_leaves_no_scene_folder(room_scene, tmp_path, monkeypatch):
    import perfception.dataset.labels as labeling

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(labeling, "label_scene_file", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        build_scene(SceneEntry("room", "scannet", SourceConfig(room_scene)), tmp_path, tiny_config())
    assert list((tmp_path / "scenes").iterdir()) == []  # neither the scene nor a half-built temporary folder
    assert (tmp_path / "work" / "room" / "fit" / "scene.npz").is_file()  # the fit is kept for the retry


def test_a_scene_another_builder_holds_is_left_alone(small_object, tmp_path):
    work = tmp_path / "work" / "toy"
    work.mkdir(parents=True)
    fd = os.open(work / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        with pytest.raises(SceneBusy):
            build_scene(SceneEntry("toy", "nerf", SourceConfig(small_object)), tmp_path, tiny_config())
    finally:
        os.close(fd)


def test_a_pickled_payload_in_a_scenes_checkpoint_never_runs(small_object, tmp_path):
    import torch

    from perfception.run.folder import claim

    fit = claim(tmp_path / "work" / "toy" / "fit", "fit")
    ran = tmp_path / "PAYLOAD_RAN"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {ran}",))

    torch.save({"format": "perfception-checkpoint", "x": Payload()}, fit / "checkpoint.pt")
    out = build_scene(SceneEntry("toy", "nerf", SourceConfig(small_object)), tmp_path, tiny_config())
    assert out.state == "defective" and "holds pickled objects other than tensors" in out.reason
    assert not ran.exists()


@pytest.mark.slow
def test_a_scene_folder_that_is_not_ours_is_never_replaced(small_object, tmp_path):
    theirs = tmp_path / "scenes" / "toy"
    theirs.mkdir(parents=True)
    (theirs / "notes.txt").write_text("someone's")
    out = build_scene(SceneEntry("toy", "nerf", SourceConfig(small_object)), tmp_path, tiny_config(random_poses=0))
    assert out.state == "defective" and "holds files that perfception did not write" in out.reason
    assert sorted(p.name for p in theirs.iterdir()) == ["notes.txt"]
