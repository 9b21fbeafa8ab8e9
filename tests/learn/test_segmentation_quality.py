"""Quality guard: segmentation trained on generated rooms beats the
majority-class baseline on a room it never saw (under a minute on 2 cores)."""

from __future__ import annotations

import numpy as np
import pytest

from perfception.geometry.classes import nyu40_to_scannet20
from perfception.geometry.synthetic.room import RoomConfig, make_room
from perfception.learn.segmentation.data import voxelize_cloud
from perfception.learn.segmentation.metrics import confusion, scores
from perfception.learn.segmentation.train import SegmentConfig, evaluate, train_run


def _room(seed: int):
    """A generated room's mesh vertices with their ScanNet-20 labels, at 10 cm voxels."""
    world = make_room(RoomConfig(seed=seed, furniture=5, spacing=0.05))
    ids = np.array([o.nyu40 for o in world.objects])[world.vertex_object]
    return voxelize_cloud(f"room{seed}", world.mesh.vertices, nyu40_to_scannet20(ids), None, 0.1)


@pytest.mark.slow
def test_segmentation_beats_the_majority_class_on_an_unseen_room(tmp_path):
    train, test = [_room(s) for s in (1, 2, 3)], [_room(9)]
    cfg = SegmentConfig(features="none", voxel_size=0.1).with_options(
        steps=30, batch_size=1, lr=0.02, checkpoint_every=1000
    )
    trainer = train_run(tmp_path / "run", cfg, train, show_progress=False)
    got = evaluate(trainer.model.eval(), cfg, test)
    seen = np.concatenate([s.labels for s in train])
    majority = np.bincount(seen[seen != 255]).argmax()
    gt = test[0].labels
    baseline = scores(confusion(np.full(len(gt), majority), gt, len(cfg.class_names)), cfg.class_names)
    # today: 16.6 % against 6.3 % (17.5 % at 60 iterations); geometry alone (no colour)
    # separates walls, floor and furniture
    assert got["miou"] >= baseline["miou"] + 0.05, (got["miou"], baseline["miou"])
    assert len(got["classes_present"]) >= 5
    # each room's confusion matrix is kept, and the rooms' sum to the total (the bench's leave-one-room-out figure)
    both = evaluate(trainer.model.eval(), cfg, [test[0], train[0]])
    assert both["per_scene"][0]["confusion"] == got["confusion"]
    np.testing.assert_array_equal(sum(np.asarray(r["confusion"]) for r in both["per_scene"]), both["confusion"])
    assert both["confusion"] != got["confusion"]
