"""Release scene folders as PeRFception's own code wrote them (its hooks run
as the oracle, :mod:`tests.radiance.perfception_oracle`): no config file,
storages tagged ``cuda:0``, a sparsified 16-layer background, the capture's
world and cameras in ``label_info.npz``; converted, rendered at the
capture's cameras and compared with svox2's render of the grid the authors'
``on_load_checkpoint`` restores; and our checkpoints read back by it."""

from __future__ import annotations

import ast

import numpy as np
import pytest
import torch

from perfception.geometry.conventions import look_at
from perfception.radiance.evaluate.metrics import psnr, render_camera
from perfception.radiance.formats.perfception_release import read_perfception_checkpoint, write_perfception_checkpoint
from perfception.radiance.formats.scene_file import load_scene
from tests.conftest import run_app
from tests.radiance.perfception_oracle import (
    REFERENCE,
    load_release,
    release_module_class,
    save_release,
    sparsify_background,
    tag_storages_cuda,
)
from tests.radiance.svox2_oracle import import_svox2, svox2_render

W = H = 24
F = 26.0
CO3D_RESO = [[128, 128, 128], [256, 256, 256]]


def similarity_from_cameras(c2w: np.ndarray):
    """The authors' ``similarity_from_cameras`` (``dataloader/data_util/co3d.py``), run from its source."""
    path = REFERENCE / "dataloader" / "data_util" / "co3d.py"
    tree = ast.parse(path.read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "similarity_from_cameras")
    ns = {"np": np}
    exec(compile(ast.fix_missing_locations(ast.Module(body=[fn], type_ignores=[])), str(path), "exec"), ns)
    return ns["similarity_from_cameras"](c2w)


def _sparse_grid(svox2, r: int, seed: int = 0):
    """A svox2 grid of ``r``^3 holding a soft ball of random SH (only its voxels
    allocated) and a 16-layer background whose dim cells the authors' sparsify drops."""
    g = svox2.SparseGrid(
        reso=8, radius=1.0, center=[0.0, 0.0, 0.0], basis_dim=9, background_nlayers=16, background_reso=8, device="cpu"
    )
    gen = torch.Generator().manual_seed(seed)
    ax = (torch.arange(r) + 0.5) / r * 2 - 1
    x, y, z = torch.meshgrid(ax, ax, ax, indexing="ij")
    d = 60 * (0.45 - torch.sqrt((x - 0.1) ** 2 + y**2 + (z + 0.05) ** 2)) * r / 128
    keep = d > 0
    n = int(keep.sum())
    links = torch.full((r, r, r), -1, dtype=torch.int32)
    links[keep] = torch.arange(n, dtype=torch.int32)
    g.links = links
    g.density_data = torch.nn.Parameter(d[keep][:, None].float())
    g.sh_data = torch.nn.Parameter(torch.randn(n, 27, generator=gen) * 0.3)
    g.background_data.data[..., :3] = torch.randn(g.background_data.shape[:-1] + (3,), generator=gen) * 0.5
    # dense on one half of the MSI's cells (data row k is cell (k // 8, k % 8)), empty on the other
    lit = (torch.arange(g.background_data.shape[0]) // 8 < 8)[:, None]
    g.background_data.data[..., 3] = (torch.rand(g.background_data.shape[:-1], generator=gen) * 40 + 2) * lit
    return g


def _world_cameras(n: int = 12):
    """Cameras on a ring around an object at a world point far from the origin (OpenCV c2w)."""
    center = np.array([3.0, -2.0, 1.5])
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = center + 4.0 * np.array([np.cos(a), np.sin(a), 0.35])
        out.append(look_at(eye, center, up=np.array([0.0, 0.0, 1.0])))
    return np.stack(out)


def _release_folder(tmp_path, svox2, r: int, reso_idx: int):
    grid = _sparse_grid(svox2, r)
    module = release_module_class()(grid, CO3D_RESO, reso_idx)
    sparsify_background(grid, sigma_thresh=1.0)
    assert (grid.background_links < 0).any() and (grid.background_links >= 0).any()
    folder = tmp_path / "plenoxel_co3d_106_12650_23736"  # a release's folder name: plenoxel_co3d_<sequence>
    ckpt = save_release(module, folder)
    tag_storages_cuda(ckpt)
    world = _world_cameras()
    T, sscale = similarity_from_cameras(world)
    sscale *= 2.2  # the loader's cam_scale_factor: cameras outside the cube
    extr = T @ world
    extr[:, :3, 3] *= sscale
    K = np.tile(np.array([[F, 0, W / 2, 0], [0, F, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), (len(world), 1, 1))
    np.savez(
        folder / "label_info.npz",
        T=T,
        sscale=sscale,
        class_label="teddybear",
        extrinsics=extr,
        intrinsics=K,
        image_sizes=np.tile([H, W], (len(world), 1)),
    )
    (folder / "class_info.txt").write_text("teddybear")
    return folder, ckpt, world, extr


def _restored(svox2, ckpt, r: int):
    """The grid the authors' on_load_checkpoint restores from ``ckpt``, as svox2 renders it (white, no MSI)."""
    shell = svox2.SparseGrid(reso=8, basis_dim=9, background_nlayers=16, background_reso=8, device="cpu")
    module = release_module_class()(shell, CO3D_RESO, 0)
    load_release(module, ckpt)
    assert tuple(shell.links.shape) == (r, r, r)
    shell.background_nlayers = 0  # svox2: use_background is background_nlayers > 0
    return shell


@pytest.fixture(scope="module")
def svox2():
    return import_svox2()


@pytest.mark.parametrize(("r", "reso_idx"), [(128, 0), (256, 1)])
def test_a_release_folder_as_perfceptions_code_writes_it_converts_and_renders_at_its_cameras(
    svox2, tmp_path, r, reso_idx
):
    folder, ckpt, world, extr = _release_folder(tmp_path, svox2, r, reso_idx)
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
    restored = _restored(svox2, ckpt, r)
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

    _release_folder(tmp_path / "release", svox2, 128, 0)
    ds = open_dataset(tmp_path / "release", cache=tmp_path / "cache")
    assert [s.label for s in ds.scenes] == ["teddybear"] and ds.class_names == ("teddybear",)


def test_our_checkpoint_loads_through_the_authors_on_load_checkpoint_and_renders_the_same(svox2, tmp_path):
    folder, ckpt, _, extr = _release_folder(tmp_path, svox2, 128, 0)
    scene = read_perfception_checkpoint(folder)
    mine = tmp_path / "ours"
    mine.mkdir()
    written = write_perfception_checkpoint(scene, mine, "co3d", quantize=True)
    restored = _restored(svox2, written, 128)
    for cam, c2w_unit in zip(scene.test_cameras, extr[::10]):
        ref = svox2_render(restored, c2w_unit, F, W, H, 1.0)
        assert psnr(render_camera(scene.grid, cam, "white", "torch").rgb, ref) >= 40.0


def test_a_bare_checkpoint_whose_resolution_cannot_be_known_is_refused_in_one_line(svox2, tmp_path):
    from perfception.errors import InputError

    folder, ckpt, _, _ = _release_folder(tmp_path, svox2, 128, 0)
    raw = torch.load(ckpt, map_location="cpu", weights_only=False)
    del raw["reso_idx"]
    bare = tmp_path / "bare"
    bare.mkdir()
    torch.save(raw, bare / "grid.ckpt")  # no layout beside it, no index; its voxels fit 128^3 and 256^3
    with pytest.raises(InputError, match=r"cannot tell the grid's resolution.*fit 128\^3, 256\^3"):
        read_perfception_checkpoint(bare / "grid.ckpt")
