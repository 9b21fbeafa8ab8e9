"""Labels onto voxels, class mapping, metrics, augmentations and training steps."""

import numpy as np
import pytest

from perfception.errors import InputError
from perfception.geometry.classes import IGNORE_LABEL, SCANNET20_IDS, SCANNET20_NAMES, nyu40_id, nyu40_to_scannet20
from perfception.geometry.labels import (
    VoxelLabels,
    check_coverage,
    check_overlap,
    nearest_labels,
    read_labelled_cloud,
    train_labels,
)
from perfception.geometry.ply import write_labelled_ply
from perfception.learn.augment import NO_AUGMENT
from perfception.learn.segmentation.data import VoxelScene, voxelize_cloud
from perfception.learn.segmentation.metrics import confusion, scores
from perfception.learn.segmentation.train import SegmentConfig, SegmentTrainer, make_batch, quantize


def test_label_transfer_takes_labels_within_5cm_only():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    labels = np.array([3, 7])
    centers = np.array([[0.04, 0.0, 0.0], [0.0, 0.06, 0.0], [1.0, 0.0, 0.049], [0.5, 0.5, 0.5]])
    vl = nearest_labels(centers, pts, labels, 0.05)
    assert vl.labels.tolist() == [3, IGNORE_LABEL, 7, IGNORE_LABEL]
    np.testing.assert_allclose(vl.distance[:3], [0.04, 0.06, 0.049], atol=1e-9)
    assert vl.share_labelled == 0.5


def test_nyu40_to_scannet20_mapping():
    ids = np.array(SCANNET20_IDS)
    np.testing.assert_array_equal(nyu40_to_scannet20(ids), np.arange(20))
    others = np.array([0, 13, 15, 17, 22, 40, 1000])
    assert set(nyu40_to_scannet20(others).tolist()) == {IGNORE_LABEL}
    assert SCANNET20_NAMES[int(nyu40_to_scannet20(np.array([nyu40_id("chair")]))[0])] == "chair"
    assert SCANNET20_NAMES[19] == "otherfurniture" and len(SCANNET20_NAMES) == 20


def test_metrics_on_hand_made_predictions():
    names = ("a", "b", "c", "d")
    gt = np.array([0, 0, 0, 1, 1, 2, IGNORE_LABEL, IGNORE_LABEL])
    pred = np.array([0, 0, 1, 1, 2, 2, 3, 0])
    cm = confusion(pred, gt, 4)
    assert cm.sum() == 6 and cm[0, 0] == 2 and cm[0, 1] == 1 and cm[1, 2] == 1
    s = scores(cm, names)
    # IoU a: 2 / (3 + 2 - 2) = 2/3; b: 1 / (2 + 2 - 1) = 1/3; c: 1 / (1 + 2 - 1) = 1/2; d absent.
    assert s["per_class"]["a"]["iou"] == pytest.approx(2 / 3)
    assert s["per_class"]["b"]["iou"] == pytest.approx(1 / 3)
    assert s["per_class"]["c"]["iou"] == pytest.approx(1 / 2)
    assert s["per_class"]["d"]["iou"] is None and s["classes_present"] == ["a", "b", "c"]
    assert s["miou"] == pytest.approx((2 / 3 + 1 / 3 + 1 / 2) / 3)
    assert s["macc"] == pytest.approx((2 / 3 + 1 / 2 + 1) / 3)
    assert s["overall_acc"] == pytest.approx(4 / 6)


def test_labelled_ply_and_npz_clouds(tmp_path):
    pts = np.random.default_rng(0).normal(size=(20, 3))
    write_labelled_ply(tmp_path / "s.labels.ply", pts, np.zeros((20, 3), np.uint8), np.full(20, nyu40_id("sofa")))
    c = read_labelled_cloud(tmp_path / "s.labels.ply")
    assert c.label_space == "nyu40" and set(train_labels(c)) == {SCANNET20_NAMES.index("sofa")}
    np.savez(tmp_path / "t.npz", points=pts, labels=np.arange(20) % 2, class_names=np.array(["x", "y"]))
    t = read_labelled_cloud(tmp_path / "t.npz")
    assert t.class_names == ("x", "y") and train_labels(t, ("x", "y")).tolist() == (np.arange(20) % 2).tolist()
    with pytest.raises(InputError, match="class table"):
        train_labels(t, SCANNET20_NAMES)
    np.savez(tmp_path / "bad.npz", points=pts, labels=np.full(20, 5), class_names=np.array(["x", "y"]))
    with pytest.raises(InputError, match="outside its class table"):
        read_labelled_cloud(tmp_path / "bad.npz")


def test_overlap_checks_catch_a_cloud_in_another_frame():
    centers = np.random.default_rng(1).uniform(0, 4, (100, 3))
    with pytest.raises(InputError, match="does not overlap"):
        check_overlap(centers, centers + 100.0, None)
    with pytest.raises(InputError, match="within reach"):
        check_coverage(VoxelLabels(np.zeros(100, np.int64), np.zeros(100), 0.01), None)
    check_coverage(VoxelLabels(np.zeros(100, np.int64), np.zeros(100), 0.5), None)


def test_quantisation_maps_each_grid_voxel_to_its_own_cell():
    rng = np.random.default_rng(5)
    idx = np.unique(rng.integers(0, 30, (500, 3)), axis=0)
    centers = (idx + 0.5) * 0.065 + np.array([1.23, -4.56, 0.78])
    q = quantize(centers, 0.065)
    assert len(np.unique(q, axis=0)) == len(idx)
    np.testing.assert_array_equal(q - q.min(0), idx - idx.min(0))


def room_scene(seed=0):
    from perfception.geometry.synthetic import RoomConfig, make_room

    world = make_room(RoomConfig(seed=seed, furniture=4, spacing=0.05))
    labels = nyu40_to_scannet20(world.object_labels[world.vertex_object])
    return voxelize_cloud("room", world.mesh.vertices, labels, world.vertex_colors(), 0.15)


@pytest.mark.slow
def test_a_few_training_steps_lower_the_loss():
    scene = room_scene()
    cfg = SegmentConfig(features="RGB", augment=NO_AUGMENT).with_options(steps=12, batch_size=1, lr=0.05)
    trainer = SegmentTrainer(cfg, [scene])
    losses = [trainer.advance()["loss"] for _ in range(12)]
    assert np.mean(losses[-3:]) < 0.6 * np.mean(losses[:3])
    batch = make_batch([scene, scene], "RGB", NO_AUGMENT, np.random.default_rng(0))
    assert batch.x.batch_size == 2 and batch.sizes[0] == batch.sizes[1] == len(scene)


def test_feature_modes_have_the_documented_channels():
    n = 10
    s = VoxelScene(
        "x",
        np.zeros((n, 3)),
        0.05,
        np.zeros(n, np.int64),
        np.linspace(-1, 100, n).astype(np.float32),
        np.ones((n, 27), np.float32),
        None,
    )
    assert s.features("none").shape == (n, 1) and s.features("D").shape == (n, 1)
    assert (
        s.features("SH").shape == (n, 27) and s.features("SH+D").shape == (n, 28) and s.features("RGB").shape == (n, 3)
    )
    assert s.features("D")[0, 0] == 0.0 and s.features("D")[-1, 0] == pytest.approx(np.log1p(100) / 4)
    cloud = VoxelScene("c", np.zeros((n, 3)), 0.05, None, None, None, np.zeros((n, 3), np.uint8))
    with pytest.raises(InputError, match="needs Plenoxel voxels"):
        cloud.features("SH+D")
