"""RGB-D scan -> initial voxel grid: geometry, outliers, blur, components, files."""

import json
import shutil

import cv2
import numpy as np
import pytest
from scipy import ndimage

from perfception.errors import DefectiveSceneError
from perfception.geometry.depth_init import InitConfig, run_init
from perfception.geometry.depth_init.voxels import connected_components
from perfception.geometry.occupancy import OccupancyGrid
from perfception.geometry.readers import open_scene
from perfception.geometry.readers.common import DepthEncoding
from perfception.geometry.synthetic import Raycaster, RoomConfig, make_room
from perfception.run.folder import write_marker
from tests.conftest import KITCHEN, needs_kitchen, run_app

SMALL = InitConfig(image_size=None, grid_resolution=96, points_per_frame=100_000)


def world_of(room_scene):
    cfg = json.loads((room_scene / "scene_meta.json").read_text())["room_config"]
    return make_room(RoomConfig(**cfg))


@pytest.fixture(scope="module")
def room_result(room_scene):
    return run_init(open_scene(room_scene), SMALL, show_progress=False)


def test_kept_points_lie_on_the_true_surfaces(room_scene, room_result):
    caster = Raycaster(world_of(room_scene))
    d = caster.distance(room_result.kept.positions)
    assert (d < SMALL.voxel_size).mean() >= 0.99
    s = room_result.summary
    assert s["frames_used"] == 24 and s["frames_blurry"] == 0
    assert s["points_kept"] + s["points_removed"] == s["voxels"]


def test_normalisation_and_grid_cover_the_kept_points(room_result):
    grid = room_result.grid
    unit = grid.normalization.to_unit(room_result.kept.positions)
    assert np.abs(unit).max() <= 1.0
    occ = grid.dense()
    g = room_result.kept.positions @ grid.world_to_grid[:3, :3].T + grid.world_to_grid[:3, 3]
    idx = np.floor(g + 0.5).astype(int)
    assert occ[idx[:, 0], idx[:, 1], idx[:, 2]].all()
    # Voxel centres map back into world space one voxel apart.
    c = grid.centers_world()[:2]
    assert grid.voxel_size_m == pytest.approx(2 * grid.normalization.radius / 96)
    assert np.allclose(np.round(grid.normalization.world_to_grid(96)[:3, :3] @ (c[1] - c[0]), 6) % 1, 0)


def test_grid_file_round_trip(room_result, tmp_path):
    room_result.grid.save(tmp_path / "grid.npz")
    back = OccupancyGrid.load(tmp_path / "grid.npz")
    np.testing.assert_array_equal(back.indices, room_result.grid.indices)
    np.testing.assert_allclose(back.world_to_grid, room_result.grid.world_to_grid)
    assert back.dilation == 1 and back.resolution == 96


def test_dilation_grows_by_one_voxel_in_26_directions():
    from perfception.geometry.normalization import Normalization

    g = OccupancyGrid(9, np.array([[4, 4, 4]], np.int16), Normalization(np.zeros(3), 1.0))
    assert len(g.dilated(1)) == 27 and len(g.dilated(2)) == 125


def test_dense_dilation_equals_repeated_26_neighbour_dilation():
    from scipy import ndimage

    from perfception.geometry.occupancy import dilate_dense

    occ = np.random.default_rng(3).uniform(size=(17, 12, 9)) > 0.97  # voxels at the borders too
    box = np.ones((3, 3, 3), bool)
    for steps in (0, 1, 2, 3):
        want = ndimage.binary_dilation(occ, box, iterations=steps) if steps else occ
        np.testing.assert_array_equal(dilate_dense(occ, steps), want)


def test_floating_depth_outliers_are_removed(room_scene, tmp_path):
    copy = tmp_path / "scan"
    shutil.copytree(room_scene, copy)
    rng = np.random.default_rng(0)
    scene = open_scene(copy)
    floaters = []
    for i in range(0, 24, 3):
        f = scene[i]
        depth = f.depth.copy()
        for _ in range(6):
            u, v = rng.integers(5, 90), rng.integers(5, 66)
            depth[v : v + 2, u : u + 2] *= rng.uniform(0.3, 0.6)  # a speck hanging in the air
            floaters.append((i, u, v))
        cv2.imwrite(str(copy / "depth" / f"{f.name}.png"), DepthEncoding.MILLIMETRES.encode(depth))
    result = run_init(open_scene(copy), SMALL, show_progress=False)
    caster = Raycaster(world_of(room_scene))
    far_removed = caster.distance(result.removed.positions) > 0.2
    assert far_removed.sum() >= 30  # the specks were seen and removed
    assert (caster.distance(result.kept.positions) < SMALL.voxel_size).mean() >= 0.99
    assert caster.distance(result.kept.positions).max() < 0.2
    assert result.summary["components"] > 30


def test_blurred_frames_are_dropped_and_sharp_ones_kept(room_scene, tmp_path):
    copy = tmp_path / "scan"
    shutil.copytree(room_scene, copy)
    blurred = [1, 4, 9, 15, 20]
    for i in blurred:
        p = copy / "color" / f"{i}.png"
        cv2.imwrite(str(p), cv2.GaussianBlur(cv2.imread(str(p)), (0, 0), 3))
    result = run_init(open_scene(copy), SMALL, show_progress=False)
    assert result.summary["frames_blurry"] == len(blurred)
    assert result.summary["frames_used"] == 24 - len(blurred)


def test_too_few_sharp_frames_is_a_defective_scene(room_scene, tmp_path):
    copy = tmp_path / "scan"
    shutil.copytree(room_scene, copy)
    for p in (copy / "color").glob("*.png"):
        cv2.imwrite(str(p), cv2.GaussianBlur(cv2.imread(str(p)), (0, 0), 3))
    with pytest.raises(DefectiveSceneError) as e:
        run_init(open_scene(copy), SMALL, show_progress=False)
    assert e.value.summary["frames_blurry"] == 24 and "blurry" in e.value.summary["defective"]


def test_components_agree_with_scipy_label():
    rng = np.random.default_rng(1)
    occ = ndimage.binary_dilation(rng.uniform(size=(30, 30, 30)) > 0.995, iterations=1)
    occ |= rng.uniform(size=occ.shape) > 0.99  # isolated voxels and diagonal touches
    coords = np.argwhere(occ)
    ours = connected_components(coords)
    ref, n = ndimage.label(occ, structure=np.ones((3, 3, 3)))
    theirs = ref[tuple(coords.T)]
    assert ours.max() + 1 == n
    pairs = np.unique(np.stack([ours, theirs], 1), axis=0)
    assert len(pairs) == n  # the same partition
    sizes = np.bincount(ours)
    assert (np.diff(sizes) <= 0).all()  # 0 is the largest


@pytest.mark.slow
@needs_kitchen
def test_kitchen_agrees_with_the_tsdf(tmp_path):
    out = tmp_path / "init"
    proc = run_app("init_from_depth.py", KITCHEN, "--out", out, "--tsdf-check", "--quiet", check=True)
    s = json.loads((out / "summary.json").read_text())
    t = s["tsdf_check"]
    assert t["precision"] >= 0.9 and t["recall"] >= 0.9 and t["chamfer_m"] < 0.03
    assert s["frames_used"] == 100 and s["points_removed"] > 0
    for key in (
        "frames_total",
        "frames_used",
        "frames_blurry",
        "frames_bad_pose",
        "points_raw",
        "points_kept",
        "points_removed",
        "components",
        "occupied_voxels",
        "grid_resolution",
        "seconds",
    ):
        assert key in s
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["voxel_size"] == 0.05 and cfg["grid_resolution"] == 256 and cfg["max_frames"] == 1500
    assert sorted(p.name for p in out.iterdir()) == [
        ".perfception.json",  # the marker that makes the folder ours
        "config.json",
        "grid.npz",
        "init.ply",
        "removed.ply",
        "summary.json",
    ]
    assert "TSDF check" in proc.stdout


def test_app_rerun_replaces_the_folder_but_never_a_file_of_the_users(room_scene, tmp_path):
    out = tmp_path / "init"
    args = [room_scene, "--out", out, "--image-size", "native", "--quiet"]
    run_app("init_from_depth.py", *args, "--grid-resolution", "64", check=True)
    first = sorted(p.name for p in out.iterdir())
    (out / "notes.txt").write_text("mine")
    refused = run_app("init_from_depth.py", *args, "--grid-resolution", "48")
    assert refused.returncode == 2 and "notes.txt: was not written by perfception" in refused.stderr
    assert (out / "notes.txt").read_text() == "mine" and json.loads((out / "config.json").read_text())[
        "grid_resolution"
    ] == 64
    (out / "notes.txt").unlink()
    run_app("init_from_depth.py", *args, "--grid-resolution", "48", check=True)
    assert sorted(p.name for p in out.iterdir()) == first  # every file of the first run replaced, none left over
    assert json.loads((out / "config.json").read_text())["grid_resolution"] == 48
    assert OccupancyGrid.load(out / "grid.npz").resolution == 48


def bad_copy(room_scene, tmp_path, edit):
    copy = tmp_path / "scan"
    shutil.copytree(room_scene, copy)
    edit(copy)
    out = tmp_path / "out"
    out.mkdir()
    (out / "previous.txt").write_text("keep me")
    write_marker(out, "init-from-depth", {"previous.txt": 7})  # a previous run's output folder
    return copy, out


def assert_untouched(out):
    assert sorted(p.name for p in out.iterdir() if p.name != ".perfception.lock") == [
        ".perfception.json",
        "previous.txt",
    ]
    assert not any(p.name.startswith(".") for p in out.parent.iterdir() if p.name.startswith(".out"))


def _zero_depth(copy):
    for p in (copy / "depth").glob("*.png"):
        cv2.imwrite(str(p), np.zeros((72, 96), np.uint16))


def _depth_in_metres(copy):
    for p in (copy / "depth").glob("*.png"):
        cv2.imwrite(str(p), np.round(cv2.imread(str(p), -1) / 1000.0).astype(np.uint16))


def _infinite_poses(copy):
    for p in (copy / "pose").glob("*.txt"):
        np.savetxt(p, np.full((4, 4), -np.inf))


@pytest.mark.parametrize(
    "spoil, said",
    [
        (_zero_depth, ("all depth maps are zero", "depth")),
        (_depth_in_metres, ("0.png", "unit")),
        (_infinite_poses, ("no usable frame", "not finite")),
    ],
    ids=["all-zero depth", "depth in the wrong unit", "infinite poses"],
)
def test_app_refuses_a_capture_it_cannot_use_and_leaves_the_output_as_it_was(room_scene, tmp_path, spoil, said):
    copy, out = bad_copy(room_scene, tmp_path, spoil)
    proc = run_app("init_from_depth.py", copy, "--out", out, "--quiet")
    assert proc.returncode == 2 and all(s in proc.stderr for s in said), proc.stderr
    assert_untouched(out)


def test_app_some_infinite_poses_are_counted(room_scene, tmp_path):
    copy = tmp_path / "scan"
    shutil.copytree(room_scene, copy)
    for i in (0, 7, 8):
        np.savetxt(copy / "pose" / f"{i}.txt", np.full((4, 4), -np.inf))
    out = tmp_path / "out"
    flags = "--image-size native --grid-resolution 48 --quiet".split()
    run_app("init_from_depth.py", copy, "--out", out, *flags, check=True)
    s = json.loads((out / "summary.json").read_text())
    assert s["frames_bad_pose"] == 3 and s["frames_total"] == 24 and s["frames_used"] == 21


def test_app_every_frame_blurred(room_scene, tmp_path):
    def blur(copy):
        for p in (copy / "color").glob("*.png"):
            cv2.imwrite(str(p), cv2.GaussianBlur(cv2.imread(str(p)), (0, 0), 4))

    copy, out = bad_copy(room_scene, tmp_path, blur)
    proc = run_app("init_from_depth.py", copy, "--out", out, "--image-size", "native", "--quiet")
    assert proc.returncode == 3 and "defective" in proc.stderr and "blurry" in proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [".perfception.json", "config.json", "summary.json"]
    s = json.loads((out / "summary.json").read_text())
    assert s["frames_blurry"] == 24 and s["frames_used"] == 0 and "blurry" in s["defective"]
