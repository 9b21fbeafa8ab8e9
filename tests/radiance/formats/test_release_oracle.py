"""Release scene folders as PeRFception's own code wrote them (its hooks run
as the oracle, :mod:`testkit.perfception_oracle`): no config file,
storages tagged ``cuda:0``, a sparsified 16-layer background, the capture's
world and cameras in ``label_info.npz``; converted, rendered at the
capture's cameras and compared with svox2's render of the grid the authors'
``on_load_checkpoint`` restores; and our checkpoints read back by it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perfception.radiance.evaluate.metrics import psnr, render_camera
from perfception.radiance.formats.perfception_release import read_perfception_checkpoint, write_perfception_checkpoint
from perfception.radiance.formats.scene_file import load_scene
from testkit.perfception_oracle import RELEASE_FOCAL, RELEASE_VIEW, release_folder, restored_grid
from testkit.svox2_oracle import import_svox2, svox2_render
from tests.conftest import run_app

W = H = RELEASE_VIEW
F = RELEASE_FOCAL


@pytest.fixture(scope="module")
def svox2():
    return import_svox2()


@pytest.mark.slow
@pytest.mark.parametrize(("r", "reso_idx"), [(128, 0), (256, 1)])
def test_a_release_folder_as_perfceptions_code_writes_it_converts_and_renders_at_its_cameras(
    svox2, tmp_path, r, reso_idx
):
    folder, ckpt, world, extr = release_folder(tmp_path, svox2, r, reso_idx)
    raw = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert "config.gin" not in {p.name for p in folder.iterdir()} and raw["reso_idx"] == reso_idx
    with pytest.raises(RuntimeError, match="CUDA"):  # the storages say cuda:0, as the releases' do
        torch.load(ckpt, weights_only=False)
    out = tmp_path / "scene"
    run_app("convert.py", folder, "--out", out, check=True)
    scene = load_scene(out / "scene.npz")  # our reader takes what convert wrote (no float16 overflow)
    assert scene.grid.resolution == r and scene.config["class_label"] == "teddybear"
    assert scene.background_model is not None and scene.background_model.nlayers == 16
    assert float(scene.background_model.density.max()) > np.finfo(np.float16).max  # stored as float32, not inf
    assert len(scene.test_cameras) == 2 and len(scene.train_cameras) == 10  # every tenth held out
    # the cameras are the capture's own, in its world frame
    assert np.allclose(np.stack([c.c2w for c in scene.test_cameras]), world[::10], atol=1e-6)
    restored = restored_grid(svox2, ckpt, r)
    for cam, c2w_unit in zip(scene.test_cameras, extr[::10]):
        ref = svox2_render(restored, c2w_unit, F, W, H, 1.0)
        assert ref.std() > 0.03  # the ball is in view
        ours = render_camera(scene.grid, cam, "white", "torch").rgb
        assert psnr(ours, ref) >= 40.0
    # render.py's test views and random poses use those cameras
    run_app("render.py", out / "scene.npz", "--out", tmp_path / "r", "--test-views", check=True)
    assert len(list((tmp_path / "r").glob("test_*.png"))) == 2
    run_app("render.py", out / "scene.npz", "--out", tmp_path / "p", "--random-poses", "3", check=True)
    import json

    poses = np.array(
        [f["transform_matrix"] for f in json.loads((tmp_path / "p" / "transforms.json").read_text())["frames"]]
    )
    dist = np.linalg.norm(poses[:, :3, 3] - np.array([3.0, -2.0, 1.5]), axis=1)
    assert np.all(
        (dist > 3.0) & (dist < 5.0)
    )  # between the capture's cameras (4 from the object), not a ring of the cube's


def test_a_release_dataset_takes_each_scenes_class_from_its_own_folder(svox2, tmp_path):
    from perfception.dataset.index import open_dataset

    release_folder(tmp_path / "release", svox2, 128, 0)
    ds = open_dataset(tmp_path / "release", cache=tmp_path / "cache")
    assert [s.label for s in ds.scenes] == ["teddybear"] and ds.class_names == ("teddybear",)


def test_our_checkpoint_loads_through_the_authors_on_load_checkpoint_and_renders_the_same(svox2, tmp_path):
    folder, ckpt, _, extr = release_folder(tmp_path, svox2, 128, 0)
    scene = read_perfception_checkpoint(folder)
    mine = tmp_path / "ours"
    mine.mkdir()
    written = write_perfception_checkpoint(scene, mine, "co3d", quantize=True)
    restored = restored_grid(svox2, written, 128)
    for cam, c2w_unit in zip(scene.test_cameras, extr[::10]):
        ref = svox2_render(restored, c2w_unit, F, W, H, 1.0)
        assert psnr(render_camera(scene.grid, cam, "white", "torch").rgb, ref) >= 40.0


def test_a_bare_checkpoint_whose_resolution_cannot_be_known_is_refused_in_one_line(svox2, tmp_path):
    from perfception.errors import InputError

    folder, ckpt, _, _ = release_folder(tmp_path, svox2, 128, 0)
    raw = torch.load(ckpt, map_location="cpu", weights_only=False)
    del raw["reso_idx"]
    bare = tmp_path / "bare"
    bare.mkdir()
    torch.save(raw, bare / "grid.ckpt")  # no layout beside it, no index; its voxels fit 128^3 and 256^3
    with pytest.raises(InputError, match=r"cannot tell the grid's resolution.*fit 128\^3, 256\^3"):
        read_perfception_checkpoint(bare / "grid.ckpt")
