"""Manifests and discovery: what a build is given, and the errors for bad rows."""

import gzip
import json

import pytest

from perfception.dataset.manifest import (
    discover_co3d,
    discover_folders,
    discover_scannet,
    parse_shard,
    read_manifest,
    select_shard,
)
from perfception.errors import InputError


@pytest.fixture
def captures(tmp_path):
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    return tmp_path


def test_csv_rows_become_entries_with_paths_relative_to_the_manifest(captures):
    m = captures / "m.csv"
    m.write_text(
        "# scenes\nid,path,kind,label,split,depth_encoding,color_intrinsics\n"
        's1,a,rgbd,chair,train,sun3d,"525,525,320,240"\n\ns2,b,co3d,,test,,\n'
    )
    e1, e2 = read_manifest(m)
    assert (e1.id, e1.kind, e1.label, e1.split) == ("s1", "rgbd", "chair", "train")
    assert e1.path == captures / "a" and e1.source.depth_encoding == "sun3d"
    assert e1.source.color_intrinsics == (525.0, 525.0, 320.0, 240.0)
    assert (e2.label, e2.split, e2.path) == (None, "test", captures / "b")


def test_json_lines_round_trip_through_to_json(captures):
    m = captures / "m.jsonl"
    m.write_text(
        json.dumps({"id": "x", "path": str(captures / "a"), "kind": "nerf", "label": "toy", "nerf_split": "train"})
        + "\n"
    )
    (e,) = read_manifest(m)
    assert e.source.split == "train" and e.label == "toy"
    again = captures / "again.jsonl"
    again.write_text(json.dumps(e.to_json()) + "\n")
    assert read_manifest(again) == [e]


@pytest.mark.parametrize(
    "row, words",
    [
        ("s1,missing,scannet", ["line 2", "missing", "does not exist", "s1"]),
        ("s1,a,lidar", ["line 2", "unknown kind 'lidar'", "scannet, rgbd, co3d, nerf"]),
        ("s 1,a,scannet", ["line 2", "not a folder name"]),
        ("s1,a,scannet,,holdout", ["line 2", "split 'holdout'"]),
        ("s1,a,scannet,,,nerf", ["line 2", "format 'nerf'"]),
        ("s1,,scannet", ["line 2", "has no path"]),
    ],
)
def test_a_bad_row_is_refused_naming_the_file_and_the_line(captures, row, words):
    m = captures / "m.csv"
    m.write_text("id,path,kind,label,split,format\n" + row + "\n")
    with pytest.raises(InputError) as e:
        read_manifest(m)
    assert str(m) in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_a_repeated_id_names_both_rows(captures):
    m = captures / "m.csv"
    m.write_text("id,path,kind\ns1,a,scannet\ns2,b,scannet\ns1,b,scannet\n")
    with pytest.raises(InputError, match=r"line 4: id 's1' is already used by line 2"):
        read_manifest(m)


def test_an_unknown_column_is_refused(captures):
    m = captures / "m.csv"
    m.write_text("id,path,kind,colour\ns1,a,scannet,red\n")
    with pytest.raises(InputError, match="unknown column colour"):
        read_manifest(m)


def test_scannet_discovery_finds_scans_and_sens_files_and_the_split_lists(tmp_path):
    (tmp_path / "scans" / "scene0000_00").mkdir(parents=True)
    (tmp_path / "scans" / "scene0001_00").mkdir()
    (tmp_path / "scans" / "scene0002_00.sens").write_bytes(b"")
    (tmp_path / "scans" / "notes.txt").write_text("x")
    (tmp_path / "scannetv2_val.txt").write_text("scene0001_00\n")
    entries = discover_scannet(tmp_path)
    assert [e.id for e in entries] == ["scene0000_00", "scene0001_00", "scene0002_00"]
    assert [e.split for e in entries] == [None, "val", None]
    assert {e.kind for e in entries} == {"scannet"}


def _co3d_category(root, name, sequences):
    cat = root / name
    cat.mkdir(parents=True)
    with gzip.open(cat / "frame_annotations.jgz", "wt") as f:
        json.dump([], f)
    for s in sequences:
        (cat / s / "images").mkdir(parents=True)
    return cat


def test_co3d_discovery_labels_every_sequence_with_its_category(tmp_path):
    _co3d_category(tmp_path, "apple", ["110_1", "120_2"])
    _co3d_category(tmp_path, "bench", ["7_3"])
    entries = discover_co3d(tmp_path)
    assert [(e.id, e.label) for e in entries] == [
        ("apple_110_1", "apple"),
        ("apple_120_2", "apple"),
        ("bench_7_3", "bench"),
    ]
    assert [e.id for e in discover_co3d(tmp_path, ["bench"])] == ["bench_7_3"]
    with pytest.raises(InputError, match="has no category chair.*apple, bench"):
        discover_co3d(tmp_path, ["chair"])


def test_folder_discovery_recognises_each_reader_format(tmp_path):
    room = tmp_path / "site" / "room"
    for d in ("color", "pose", "intrinsic"):
        (room / d).mkdir(parents=True)
    (tmp_path / "toy").mkdir()
    (tmp_path / "toy" / "transforms.json").write_text("{}")
    _co3d_category(tmp_path / "co3d", "apple", ["1_2"])
    (tmp_path / "empty").mkdir()
    entries = {e.id: e.kind for e in discover_folders(tmp_path)}
    assert entries == {"site_room": "scannet", "toy": "nerf", "co3d_apple_1_2": "co3d"}


def test_discovery_in_an_empty_root_says_what_it_looked_for(tmp_path):
    with pytest.raises(InputError, match="no scans/scene"):
        discover_scannet(tmp_path)


def test_shards_split_the_entries_without_overlap(captures):
    m = captures / "m.csv"
    m.write_text("id,path,kind\n" + "".join(f"s{i},a,scannet\n" for i in range(7)))
    entries = read_manifest(m)
    parts = [select_shard(entries, (i, 3)) for i in range(3)]
    assert [e.id for e in parts[1]] == ["s1", "s4"]
    assert sorted(e.id for p in parts for e in p) == sorted(e.id for e in entries)
    assert parse_shard("2/3") == (2, 3)
    for bad in ("3/3", "1", "a/b", "0/0"):
        with pytest.raises(InputError, match=r"^shard .*: not I/N"):  # the field; the app names it --shard
            parse_shard(bad)
