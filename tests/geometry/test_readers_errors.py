"""Every bad input gives one clear error that names the file."""

import gzip
import shutil

import cv2
import numpy as np
import pytest

from perfception.errors import InputError
from perfception.geometry.readers import open_scene
from perfception.geometry.readers.common import DepthEncoding, EmptyDepthError
from perfception.geometry.synthetic import RoomConfig, make_room, render_views, room_trajectory
from perfception.geometry.synthetic.export import write_sens_file


@pytest.fixture(scope="module")
def views():
    world = make_room(RoomConfig(seed=5, furniture=3, spacing=0.08))
    cams = room_trajectory(world, 3, 48, 36, seed=5)
    return cams, render_views(world, cams, supersample=1)


@pytest.fixture
def sevenscenes(views, tmp_path):
    """A 3-frame 7-Scenes-style folder."""
    cams, vs = views
    d = tmp_path / "seq"
    d.mkdir()
    np.savetxt(d / "camera-intrinsics.txt", cams[0].K)
    for i, (c, v) in enumerate(zip(cams, vs)):
        cv2.imwrite(str(d / f"frame-{i:06d}.color.png"), cv2.cvtColor(v.color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(d / f"frame-{i:06d}.depth.png"), DepthEncoding.MILLIMETRES.encode(v.depth))
        np.savetxt(d / f"frame-{i:06d}.pose.txt", c.c2w)
    return d


def error_of(fn) -> str:
    with pytest.raises(InputError) as e:
        fn()
    return str(e.value)


def test_the_fixture_itself_reads(sevenscenes):
    assert [f.depth.max() > 0 for f in open_scene(sevenscenes)] == [True] * 3


def test_missing_depth_file(sevenscenes):
    (sevenscenes / "frame-000001.depth.png").unlink()
    msg = error_of(lambda: open_scene(sevenscenes))
    assert "frame-000001.depth.png" in msg and "missing" in msg


def test_corrupt_colour_image(sevenscenes):
    p = sevenscenes / "frame-000002.color.png"
    p.write_bytes(p.read_bytes()[:60])
    scene = open_scene(sevenscenes)
    msg = error_of(lambda: scene[2])
    assert "frame-000002.color.png" in msg and "corrupt" in msg


def test_non_rigid_pose(sevenscenes):
    p = sevenscenes / "frame-000001.pose.txt"
    np.savetxt(p, np.loadtxt(p) * np.array([[2.0], [2.0], [2.0], [1.0]]))
    msg = error_of(lambda: open_scene(sevenscenes))
    assert "frame-000001.pose.txt" in msg and "rigid" in msg


def test_malformed_pose_file(sevenscenes):
    (sevenscenes / "frame-000000.pose.txt").write_text("1 0 0\n0 1 0\n")
    msg = error_of(lambda: open_scene(sevenscenes))
    assert "frame-000000.pose.txt" in msg and "4x4" in msg


def test_all_poses_infinite(sevenscenes):
    for i in range(3):
        np.savetxt(sevenscenes / f"frame-{i:06d}.pose.txt", np.full((4, 4), -np.inf))
    msg = error_of(lambda: open_scene(sevenscenes))
    assert str(sevenscenes) in msg and "no usable frame" in msg and "not finite" in msg


def test_colour_depth_size_mismatch(sevenscenes):
    p = sevenscenes / "frame-000001.depth.png"
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p), -1), (24, 18), interpolation=cv2.INTER_NEAREST))
    msg = error_of(lambda: open_scene(sevenscenes)[1])
    assert "frame-000001.depth.png" in msg and "24x18" in msg


def test_depth_in_the_wrong_unit(sevenscenes):
    p = sevenscenes / "frame-000000.depth.png"
    metres = cv2.imread(str(p), -1) / 1000.0
    cv2.imwrite(str(p), np.round(metres).astype(np.uint16))  # whole metres written as if millimetres
    msg = error_of(lambda: open_scene(sevenscenes)[0])
    assert "frame-000000.depth.png" in msg and "unit" in msg


def test_empty_depth(sevenscenes):
    p = sevenscenes / "frame-000000.depth.png"
    cv2.imwrite(str(p), np.zeros((36, 48), np.uint16))
    with pytest.raises(EmptyDepthError) as e:
        open_scene(sevenscenes)[0]
    assert "frame-000000.depth.png" in str(e.value) and "no valid pixel" in str(e.value)


def test_depth_that_is_not_16_bit(sevenscenes):
    p = sevenscenes / "frame-000000.depth.png"
    cv2.imwrite(str(p), np.full((36, 48, 3), 128, np.uint8))
    msg = error_of(lambda: open_scene(sevenscenes)[0])
    assert "frame-000000.depth.png" in msg and "16-bit" in msg


def test_missing_intrinsics(sevenscenes):
    (sevenscenes / "camera-intrinsics.txt").unlink()
    msg = error_of(lambda: open_scene(sevenscenes))
    assert "camera-intrinsics.txt" in msg and "585" in msg


def test_unknown_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    msg = error_of(lambda: open_scene(tmp_path))
    assert str(tmp_path) in msg and "ScanNet" in msg


def test_missing_path(tmp_path):
    msg = error_of(lambda: open_scene(tmp_path / "nope"))
    assert "nope" in msg and "does not exist" in msg


def test_truncated_sens(views, tmp_path):
    cams, vs = views
    p = write_sens_file(tmp_path / "a.sens", cams, vs)
    p.write_bytes(p.read_bytes()[:-500])
    msg = error_of(lambda: open_scene(p))
    assert "a.sens" in msg and "truncated" in msg


def test_foreign_sens(tmp_path):
    (tmp_path / "b.sens").write_bytes(b"\x07\x00\x00\x00" + b"\x00" * 100)
    msg = error_of(lambda: open_scene(tmp_path / "b.sens"))
    assert "b.sens" in msg and "version" in msg


def test_bad_transforms_json(object_scene, tmp_path):
    copy = tmp_path / "obj"
    shutil.copytree(object_scene, copy)
    (copy / "transforms.json").write_text('{"frames": [}')
    msg = error_of(lambda: open_scene(copy))
    assert "transforms.json" in msg and "JSON" in msg


def test_corrupt_co3d_annotations(tmp_path):
    cat = tmp_path / "toy"
    (cat / "seq").mkdir(parents=True)
    (cat / "frame_annotations.jgz").write_bytes(gzip.compress(b"[{")[:-4])
    msg = error_of(lambda: open_scene(cat / "seq"))
    assert "frame_annotations.jgz" in msg


def test_scannet_missing_depth(room_scene, tmp_path):
    copy = tmp_path / "scan"
    shutil.copytree(room_scene, copy)
    (copy / "depth" / "4.png").unlink()
    msg = error_of(lambda: open_scene(copy))
    assert "4.png" in msg and "depth" in msg


def test_unknown_depth_encoding(sevenscenes):
    msg = error_of(lambda: open_scene(sevenscenes, depth_encoding="inches"))
    assert "inches" in msg and "sun3d" in msg
