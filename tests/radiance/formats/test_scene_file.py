import numpy as np
import pytest
import torch

from perfception.errors import InputError
from perfception.geometry.camera import Camera
from perfception.radiance.evaluate.metrics import render_camera
from perfception.radiance.formats.scene_file import (
    SceneFile,
    dequantize_sh,
    load_scene,
    quantize_sh,
    quantized_grid,
    save_scene,
)
from tests.radiance.helpers import random_grid


@pytest.fixture
def saved(tmp_path):
    grid = random_grid(r=12, fill=0.3, seed=21, density_range=(0.0, 30.0))
    cam = Camera(24, 18, 20.0, 20.0, 11.5, 8.5, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -3.0], [0, 0, 0, 1]]))
    sf = SceneFile(
        grid,
        {"type": "constant", "color": [1.0, 1.0, 1.0]},
        [cam],
        [cam],
        ["a"],
        ["b"],
        {"steps": 3},
        {"psnr_mean": 12.5},
    )
    path = tmp_path / "scene.npz"
    size = save_scene(path, sf)
    return grid, cam, path, size


def test_quantisation_error_is_at_most_half_a_step():
    sh = np.random.default_rng(0).normal(size=(500, 27)).astype(np.float32)
    q, lo, sc = quantize_sh(sh)
    assert q.dtype == np.uint8 and q.min() == 0 and q.max() == 255
    assert np.all(np.abs(dequantize_sh(q, lo, sc) - sh) <= sc / 2 + 1e-6)


def test_save_load_round_trip_is_within_the_stored_precision(saved):
    # Against the original float grid, not the quantiser itself: density is
    # stored exactly (float32), each SH channel to half of (max - min) / 255
    # of that channel, the coordinates, cameras and tables unchanged.
    grid, cam, path, size = saved
    assert size == path.stat().st_size > 0
    back = load_scene(path)
    assert torch.equal(back.grid.coords, grid.coords) and back.grid.resolution == 12
    torch.testing.assert_close(back.grid.density, grid.density, rtol=0, atol=0)
    sh = grid.sh.numpy().astype(np.float64)
    half_step = (sh.max(0) - sh.min(0)) / 255 / 2
    err = np.abs(back.grid.sh.numpy() - sh)
    assert np.all(err <= half_step[None] * (1 + 1e-5) + 1e-7)
    assert np.all(err.max(0) > 0.25 * half_step)  # really quantised: the error is not zero
    np.testing.assert_allclose(back.grid.world_to_grid, grid.world_to_grid)
    np.testing.assert_allclose(back.test_cameras[0].c2w, cam.c2w)
    assert (
        back.train_names == ["a"] and back.metrics["psnr_mean"] == 12.5 and back.background["color"] == [1.0, 1.0, 1.0]
    )
    # The loaded scene renders like the float grid, to within what 8-bit SH allow.
    a = render_camera(back.grid, cam, "white").rgb
    b = render_camera(grid, cam, "white").rgb
    assert 0 < np.abs(a - b).max() < 0.02


def test_the_quantisation_cost_reported_is_that_of_the_saved_file(saved):
    grid, cam, path, _ = saved
    np.testing.assert_array_equal(
        render_camera(quantized_grid(grid), cam, "white").rgb, render_camera(load_scene(path).grid, cam, "white").rgb
    )


def test_truncated_and_foreign_files_are_clear_errors(saved, tmp_path):
    _, _, path, _ = saved
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match="cut.npz.*(truncated|cannot be read)"):
        load_scene(cut)
    other = tmp_path / "other.npz"
    np.savez(other, weights=np.zeros(3))
    with pytest.raises(InputError, match="other.npz.*not a perfception"):
        load_scene(other)
    with pytest.raises(InputError, match="missing"):
        load_scene(tmp_path / "none.npz")


def test_wrong_version_and_bad_indices_are_refused(saved, tmp_path):
    _, _, path, _ = saved
    data = dict(np.load(path))
    for name, edit in (
        ("v3.npz", {"format_version": np.array(3)}),
        ("bad.npz", {"voxel_index": data["voxel_index"][::-1].copy()}),
    ):
        np.savez(tmp_path / name, **{**data, **edit})
        with pytest.raises(InputError, match=name):
            load_scene(tmp_path / name)


def test_version_2_keeps_the_background_model_and_version_1_files_still_load(tmp_path, saved):
    from scipy.spatial.transform import Rotation

    from perfception.geometry.normalization import Normalization
    from perfception.radiance.render.background import Background

    grid, cam, path, _ = saved
    # version 1: the same file without a background model, as older perfception wrote it
    data = dict(np.load(path))
    np.savez(tmp_path / "v1.npz", **{**data, "format_version": np.array(1)})
    old = load_scene(tmp_path / "v1.npz")
    assert old.background_model is None and old.background["type"] == "constant"
    assert torch.equal(old.grid.coords, grid.coords)

    g = torch.Generator().manual_seed(2)
    bg = Background.empty(3, 4, density=0.0)
    bg.color.copy_(torch.randn(bg.color.shape, generator=g))
    bg.density.copy_(torch.rand(bg.density.shape, generator=g) * 50)
    bg = bg.drop_below(10.0)  # some texels dropped
    assert 0 < int(bg.active.sum()) < bg.num_texels
    rot = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    import dataclasses

    turned = dataclasses.replace(grid, normalization=Normalization(np.array([0.5, -1.0, 2.0]), 1.7, rot), _cache={})
    save_scene(tmp_path / "v2.npz", SceneFile(turned, {"type": "msi"}, [cam], [cam], ["a"], ["b"], background_model=bg))
    back = load_scene(tmp_path / "v2.npz")
    assert int(np.load(tmp_path / "v2.npz")["format_version"]) == 2
    m = back.background_model
    assert m is not None and (m.nlayers, m.height, m.width) == (3, 4, 8) and m.brightness == 0.5
    assert torch.equal(m.active, bg.active)
    torch.testing.assert_close(m.density, bg.density, rtol=1e-3, atol=0)  # float16
    step = (bg.color[bg.active].amax(0) - bg.color[bg.active].amin(0)) / 255
    assert bool((((m.color - bg.color)[bg.active]).abs() <= step / 2 + 1e-6).all())
    assert float(m.color[~bg.active].abs().max()) == 0
    np.testing.assert_allclose(back.grid.normalization.rotation, rot, atol=1e-12)
    np.testing.assert_allclose(back.grid.world_to_grid, turned.world_to_grid, atol=1e-12)


def test_the_test_cameras_at_other_evaluation_poses_round_trip_and_are_checked(saved, tmp_path):
    grid, cam, path, _ = saved
    assert load_scene(path).refined_test_cameras == {}  # none stored, none loaded
    turned = np.eye(4)
    turned[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    moved = Camera(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.c2w @ turned)
    sf = SceneFile(
        grid, {"type": "constant", "color": [1.0] * 3}, [cam], [cam], refined_test_cameras={"aligned": [moved]}
    )
    save_scene(tmp_path / "r.npz", sf)
    back = load_scene(tmp_path / "r.npz")
    assert list(back.refined_test_cameras) == ["aligned"]
    np.testing.assert_allclose(back.refined_test_cameras["aligned"][0].c2w, moved.c2w)
    np.testing.assert_allclose(back.test_cameras[0].c2w, cam.c2w)  # the recorded ones stay as they were
    with pytest.raises(ValueError, match="one per test camera"):
        save_scene(tmp_path / "x.npz", SceneFile(grid, {}, [cam], [cam], refined_test_cameras={"aligned": []}))
    with pytest.raises(ValueError, match="'guessed'"):
        save_scene(tmp_path / "x.npz", SceneFile(grid, {}, [cam], [cam], refined_test_cameras={"guessed": [moved]}))
    # a file whose sets disagree is refused on load, naming it
    data = dict(np.load(tmp_path / "r.npz"))
    for k in ("c2w", "intrinsics", "size", "distortion"):
        data[f"test_aligned_{k}"] = np.concatenate([data[f"test_aligned_{k}"]] * 2)
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(InputError, match="bad.npz.*2 aligned test cameras for 1"):
        load_scene(tmp_path / "bad.npz")


def test_a_box_grid_round_trips_and_renders_the_same(tmp_path):
    """A box (svox2's per-axis radius) is kept in world_to_grid; loaded, it
    renders as before, on both backends."""
    from perfception.geometry.normalization import Normalization
    from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
    from testkit.svox2_oracle import camera, our_scene

    scene = our_scene(False, box=True)
    path = tmp_path / "scene.npz"
    save_scene(path, scene)
    back = load_scene(path)
    np.testing.assert_allclose(back.grid.normalization.radii, [1.7, 0.9, 1.2], rtol=1e-12)
    cam, _ = camera([0.3, -3.5, 1.0], scene.grid.normalization.center)
    before = render_camera(quantized_grid(scene.grid), cam, "white", "torch").rgb
    for backend in ("torch", "kernel"):
        np.testing.assert_allclose(render_camera(back.grid, cam, "white", backend).rgb, before, atol=2e-5)
    # read as a cube, the same voxels would render elsewhere: the box is what the file keeps
    g = back.grid
    norm = g.normalization
    cube = PlenoxelGrid.from_coords(
        g.resolution, g.coords, Normalization(norm.center, 1.7, norm.rotation), sh=g.sh, dens=g.density
    )
    assert np.abs(render_camera(cube, cam, "white", "torch").rgb - before).max() > 0.1
    # and a world_to_grid that is not world_to_unit then a per-axis scale is refused
    data = dict(np.load(path))
    data["world_to_grid"][0, 1] += 0.5
    np.savez(tmp_path / "sheared.npz", **data)
    with pytest.raises(InputError, match="sheared.npz.*do not fit together"):
        load_scene(tmp_path / "sheared.npz")
