"""Generated scenes written in each format read back to what was written."""

import json
import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perfception.geometry.camera import Camera
from perfception.geometry.readers import detect_format, open_scene
from perfception.geometry.readers.common import DepthEncoding
from perfception.geometry.synthetic import RoomConfig, make_room, render_views, room_trajectory
from perfception.geometry.synthetic.export import write_co3d_sequence, write_sens_file


@pytest.fixture(scope="module")
def room_views():
    world = make_room(RoomConfig(seed=11, furniture=4, spacing=0.06))
    cams = room_trajectory(world, 6, 64, 48, seed=11)
    return cams, render_views(world, cams, supersample=1)


def mm(depth):
    """Depth as stored in millimetres and read back."""
    return DepthEncoding.MILLIMETRES.decode(DepthEncoding.MILLIMETRES.encode(depth))


def assert_same_camera(a: Camera, b: Camera, atol=1e-6):
    assert (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], atol=atol)
    np.testing.assert_allclose(a.c2w, b.c2w, atol=atol)


def test_scannet_export_reads_back_exactly(room_scene):
    scene = open_scene(room_scene)
    assert scene.format == "scannet" and len(scene) == 24
    meta = json.loads((room_scene / "scene_meta.json").read_text())
    from perfception.geometry.synthetic.room import make_room as mk

    world = mk(RoomConfig(**meta["room_config"]))
    cams = room_trajectory(world, 24, 96, 72, seed=3)
    views = render_views(world, cams[:3], supersample=2)
    for i in range(3):
        f = scene[i]
        assert_same_camera(f.camera, cams[i])
        np.testing.assert_array_equal(f.color, views[i].color)
        np.testing.assert_array_equal(f.depth, mm(views[i].depth))
        np.testing.assert_array_equal(f.labels, views[i].labels)


def test_scannet_skips_and_counts_infinite_poses(room_scene, tmp_path):
    copy = tmp_path / "scan"
    shutil.copytree(room_scene, copy)
    for i in (2, 5):
        np.savetxt(copy / "pose" / f"{i}.txt", np.full((4, 4), -np.inf))
    scene = open_scene(copy)
    assert len(scene) == 22 and scene.skipped_count("bad_pose") == 2
    assert [s.name for s in scene.skipped] == ["2", "5"]
    assert scene.names[:3] == ["0", "1", "3"]


def test_sens_file_decodes_to_the_cameras_it_was_written_from(room_views, tmp_path):
    cams, views = room_views
    path = write_sens_file(tmp_path / "scene.sens", cams, views, color_format="png")
    assert detect_format(tmp_path) == "scannet-sens"
    scene = open_scene(path)
    assert len(scene) == len(cams)
    for i, cam in enumerate(cams):
        f = scene[i]
        assert_same_camera(f.camera, cam, atol=1e-4)  # poses are stored as float32
        np.testing.assert_array_equal(f.color, views[i].color)
        np.testing.assert_array_equal(f.depth, mm(views[i].depth))


def test_sens_skips_infinite_poses(room_views, tmp_path):
    cams, views = room_views
    bad = [c.with_pose(np.full((4, 4), -np.inf)) if i == 1 else c for i, c in enumerate(cams)]
    scene = open_scene(write_sens_file(tmp_path / "s.sens", bad, views))
    assert len(scene) == len(cams) - 1 and scene.skipped_count("bad_pose") == 1
    assert scene[1].name == "000002"


@pytest.mark.parametrize("fmt", ["ndc_norm_image_bounds", "ndc_isotropic"])
def test_co3d_fixture_decodes_to_known_cameras(room_views, tmp_path, fmt):
    cams, views = room_views
    # CO3D principal points are rarely centred: shift one to catch sign errors.
    cams = [Camera(c.width, c.height, c.fx, c.fy * 1.02, c.cx + 3.0, c.cy - 2.0, c.c2w) for c in cams]
    seq = write_co3d_sequence(tmp_path, "toy", "seq_a", cams, views, fmt, depth_scale=0.5)
    write_co3d_sequence(tmp_path, "toy", "seq_b", cams[:2], views[:2], fmt)
    assert detect_format(seq) == "co3d"
    scene = open_scene(seq)
    assert len(scene) == len(cams) and scene.metadata["sequence"] == "seq_a"
    for i, cam in enumerate(cams):
        f = scene[i]
        assert_same_camera(f.camera, cam, atol=1e-6)
        d = views[i].depth
        ok = d > 0
        np.testing.assert_allclose(f.depth[ok], d[ok], rtol=2e-3)  # float16 storage
        assert f.mask is not None
    # The category folder holds two sequences: the name must be given.
    from perfception.errors import InputError

    with pytest.raises(InputError, match="2 sequences"):
        open_scene(tmp_path / "toy")
    assert len(open_scene(tmp_path / "toy", sequence="seq_b")) == 2


def test_nerf_object_scene_reads_back(object_scene):
    scene = open_scene(object_scene)
    assert scene.format == "nerf" and len(scene) == 20
    frames = json.loads((object_scene / "transforms.json").read_text())["frames"]
    f = scene[0]
    assert f.alpha is not None and f.depth is not None
    # The alpha covers exactly the pixels whose depth hit the object.
    assert ((f.alpha > 0.99) <= (f.depth > 0)).all()
    for cam in scene.cameras:
        assert np.dot(cam.forward, -cam.center / np.linalg.norm(cam.center)) > 0.9999
    assert frames[0]["cx"] == pytest.approx(scene.cameras[0].cx + 0.5)


def test_nerf_skips_frames_whose_image_is_missing(object_scene, tmp_path):
    copy = tmp_path / "obj"
    shutil.copytree(object_scene, copy)
    for i in (3, 4, 7):
        (copy / "images" / f"r_{i}.png").unlink()
    scene = open_scene(copy)
    assert len(scene) == 17 and scene.skipped_count("missing_file") == 3


def write_tum(folder, cams, views, drop_depth_of=()):
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb, dep, gt = ["# rgb"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for i, (c, v) in enumerate(zip(cams, views)):
        t = 100.0 + i * 0.1
        cv2.imwrite(str(folder / "rgb" / f"{t:.6f}.png"), cv2.cvtColor(v.color, cv2.COLOR_RGB2BGR))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i not in drop_depth_of:
            td = t + 0.007
            cv2.imwrite(str(folder / "depth" / f"{td:.6f}.png"), np.round(v.depth * 5000).astype(np.uint16))
            dep.append(f"{td:.6f} depth/{td:.6f}.png")
        q = Rotation.from_matrix(c.c2w[:3, :3]).as_quat()
        gt.append(f"{t - 0.004:.6f} " + " ".join(f"{x:.9f}" for x in (*c.c2w[:3, 3], *q)))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (folder / name).write_text("\n".join(lines) + "\n")
    (folder / "camera.txt").write_text(f"{cams[0].fx} {cams[0].fy} {cams[0].cx} {cams[0].cy}\n")


def test_tum_associates_by_time(room_views, tmp_path):
    cams, views = room_views
    write_tum(tmp_path / "rgbd_dataset_freiburg1_synthetic", cams, views, drop_depth_of=(2,))
    scene = open_scene(tmp_path / "rgbd_dataset_freiburg1_synthetic")
    assert scene.format == "tum" and len(scene) == len(cams) - 1
    assert scene.skipped_count("missing_file") == 1 and scene.metadata["calibration"] == "camera.txt"
    keep = [0, 1, 3, 4, 5]
    for j, i in enumerate(keep):
        f = scene[j]
        assert_same_camera(f.camera, cams[i], atol=1e-6)
        np.testing.assert_allclose(f.depth, np.round(views[i].depth * 5000) / 5000, atol=2.1e-4)


def test_co3d_ndc_intrinsics_follow_the_published_formula():
    from pathlib import Path

    from perfception.geometry.readers.co3d import intrinsics_from_ndc

    # CO3D: principal_point_px = -(p - 1) * half_size, focal_px = f * half_size,
    # half_size = (W/2, H/2) or min(W, H)/2; image sizes are [H, W]; -0.5 to centre-origin.
    fx, fy, cx, cy = intrinsics_from_ndc([2.0, 2.5], [0.1, -0.2], [48, 64], "ndc_norm_image_bounds", Path("x"))
    assert (fx, fy, cx, cy) == pytest.approx((64.0, 60.0, 28.3, 28.3))
    fx, fy, cx, cy = intrinsics_from_ndc([2.0, 2.5], [0.1, -0.2], [48, 64], "ndc_isotropic", Path("x"))
    assert (fx, fy, cx, cy) == pytest.approx((48.0, 60.0, 29.1, 28.3))


def test_sevenscenes_colour_is_resampled_onto_the_depth_camera(tmp_path):
    """A colour camera with another focal length (7-Scenes: ~525 px colour, 585 px depth)."""
    import dataclasses

    world = make_room(RoomConfig(seed=12, furniture=3, spacing=0.06))
    depth_cams = room_trajectory(world, 2, 80, 60, seed=12)
    color_cams = [dataclasses.replace(c, fx=c.fx * 0.9, fy=c.fy * 0.9) for c in depth_cams]
    d_views = render_views(world, depth_cams, supersample=1)
    c_views = render_views(world, color_cams, supersample=1)
    np.savetxt(tmp_path / "camera-intrinsics.depth.txt", depth_cams[0].K)
    np.savetxt(tmp_path / "camera-intrinsics.color.txt", color_cams[0].K)
    for i, (cam, dv, cv) in enumerate(zip(depth_cams, d_views, c_views)):
        cv2.imwrite(str(tmp_path / f"frame-{i:06d}.color.png"), cv2.cvtColor(cv.color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp_path / f"frame-{i:06d}.depth.png"), DepthEncoding.MILLIMETRES.encode(dv.depth))
        np.savetxt(tmp_path / f"frame-{i:06d}.pose.txt", cam.c2w)
    scene = open_scene(tmp_path)
    assert "registration" in scene.metadata
    f = scene[0]
    assert_same_camera(f.camera, depth_cams[0])
    err = np.abs(f.color.astype(float) - d_views[0].color.astype(float)).mean()
    raw = np.abs(c_views[0].color.astype(float) - d_views[0].color.astype(float)).mean()
    assert err < 0.4 * raw  # resampled colour lines up with the depth camera's view
