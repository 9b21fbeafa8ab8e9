"""Where a run's splits come from, and that a scene is never in two."""

from __future__ import annotations

import json

import pytest

from perfception.dataset.splits import (
    ALL,
    SPLITS,
    read_split_file,
    refuse_training_scenes,
    resolve_splits,
    scene_key,
    seeded_splits,
)
from perfception.errors import InputError


def _flat(splits):
    return [n for s in SPLITS for n in splits.members[s]]


def test_the_seeded_split_covers_every_scene_once_and_adding_scenes_moves_none():
    names = [f"room{i:03d}" for i in range(200)]
    a = seeded_splits(names, seed=3)
    assert sorted(_flat(a)) == sorted(names) and len(set(_flat(a))) == len(names)
    sizes = [len(a.members[s]) for s in SPLITS]
    assert 140 <= sizes[0] <= 180 and 8 <= sizes[1] <= 32 and 8 <= sizes[2] <= 32  # 80/10/10 by hash
    b = seeded_splits(names + [f"new{i}" for i in range(50)], seed=3)
    for s in SPLITS:
        assert set(a.members[s]) <= set(b.members[s]), s
    assert seeded_splits(names, seed=4).members != a.members  # the seed matters
    small = seeded_splits(["a", "b", "c"], seed=0)
    assert all(len(small.members[s]) == 1 for s in SPLITS)  # 3 scenes: one in each
    assert a.names(ALL) == set(names) and a.pick(["room000", "x"], ALL) == [0]


def test_splits_come_from_the_file_then_the_dataset_then_scannet_then_the_seed(tmp_path):
    names = ["plenoxel_scannet_scene0000_00", "plenoxel_scannet_scene0001_00", "plenoxel_scannet_scene0002_00"]
    (tmp_path / "scannet").mkdir()
    (tmp_path / "scannet" / "scannetv2_train.txt").write_text("scene0000_00\nscene0001_00\n")
    (tmp_path / "scannet" / "scannetv2_val.txt").write_text("scene0002_00\n")
    lists = resolve_splits(names, None, None, tmp_path / "scannet")
    assert "ScanNet's official lists" in lists.source
    assert lists.pick(names, "train") == [0, 1] and lists.pick(names, "val") == [2]  # release names match ids
    own = resolve_splits(names, ["val", "train", "test"], None, tmp_path / "scannet")
    assert own.pick(names, "val") == [0] and "dataset's own" in own.source
    partly = resolve_splits(names, ["val", None, "test"], None, tmp_path / "scannet")
    assert partly.source == lists.source  # the dataset's own only when every scene has one
    f = tmp_path / "mine.json"
    f.write_text(json.dumps({"train": ["scene0002_00"], "val": ["scene0000_00"]}))
    mine = resolve_splits(names, ["val", "train", "test"], f, tmp_path / "scannet")
    assert mine.pick(names, "train") == [2] and mine.pick(names, "test") == [] and "mine.json" in mine.source
    assert resolve_splits(names).source.startswith("a seeded")
    assert scene_key("plenoxel_scannet_scene0001_00") == "scene0001_00" and scene_key("apple_1") == "apple_1"


def test_a_scene_in_two_splits_and_malformed_files_are_refused_in_one_line(tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"train": ["a", "scene0001_00"], "val": ["b", "plenoxel_scannet_scene0001_00"]}))
    with pytest.raises(InputError, match=r"s.json.*'plenoxel_scannet_scene0001_00' is in both the train and the val"):
        read_split_file(f)
    for text, problem in (
        ('["a", "b"]', "an object"),
        ('{"training": ["a"]}', "train / val / test lists"),
        ('{"train": "a"}', "not a list"),
        ('{"train": ["a", 3]}', "holds 3"),
    ):
        f.write_text(text)
        with pytest.raises(InputError, match=problem):
            read_split_file(f)
    f.write_text(json.dumps({"source": "x", "splits": {"train": ["a"], "val": ["b"], "test": []}}))
    assert read_split_file(f).names("val") == {"b"}  # a run's own record reads back


def test_scoring_the_scenes_a_model_trained_on_is_refused(tmp_path):
    refuse_training_scenes(["b", "c"], ["a"], tmp_path, "val")
    with pytest.raises(InputError, match=r"trained on 1 of the scenes in the val split \(scene0003_00\)"):
        refuse_training_scenes(["plenoxel_scannet_scene0003_00", "c"], ["scene0003_00"], tmp_path, "val")
