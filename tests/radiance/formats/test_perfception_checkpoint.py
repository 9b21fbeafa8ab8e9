"""PeRFception release checkpoints (genuine Lightning containers) into our
scenes, and our scenes into that layout and back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perfception.errors import InputError
from perfception.geometry.voxel_index import linear_index
from perfception.radiance.formats.perfception_release import read_perfception_checkpoint, write_perfception_checkpoint
from perfception.radiance.formats.scene_file import quantized_background
from testkit.lightning_release import voxels_of, write_release
from testkit.svox2_oracle import our_scene


@pytest.mark.parametrize("quantize", [True, False])
def test_a_lightning_release_checkpoint_reads_voxel_for_voxel(tmp_path, quantize):
    module = write_release(tmp_path / "plenoxel_co3d_1_2_3", quantize=quantize, background_nlayers=3)
    raw = torch.load(tmp_path / "plenoxel_co3d_1_2_3" / "last.ckpt", weights_only=False)
    assert {"pytorch-lightning_version", "hyper_parameters", "callbacks", "state_dict", "reso_idx"} <= set(raw)
    assert type(raw["hyper_parameters"]).__name__ == "AttributeDict"  # the real container, read without its code
    scene = read_perfception_checkpoint(tmp_path / "plenoxel_co3d_1_2_3")
    coords, density, sh = voxels_of(module)
    g = scene.grid
    assert g.resolution == 16 and g.num_voxels == len(coords)
    assert scene.background_model is not None and scene.background_model.nlayers == 3
    # a scene with a background is held in axes turned onto the MSI's poles:
    # ours (x, y, z) = theirs (z, x, y); match voxel for voxel through that turn
    theirs = linear_index(coords, 16)
    ours = linear_index(g.coords.numpy().astype(np.int64)[:, [1, 2, 0]], 16)
    order_t, order_o = np.argsort(theirs), np.argsort(ours)
    assert np.array_equal(theirs[order_t], ours[order_o])
    assert np.allclose(g.density.numpy()[order_o], density[order_t], atol=1e-5)
    step = (sh.max(0) - sh.min(0)) / 255
    dc = [0, 9, 18]  # degree 0 is unchanged by the turn
    err = np.abs(g.sh.numpy()[order_o][:, dc] - sh[order_t][:, dc])
    assert np.all(err <= (step[dc] / 2 if quantize else 0) + 1e-5)


def test_a_scannet_release_keeps_the_scans_world_frame(tmp_path):
    folder = tmp_path / "plenoxel_scannet_scene0000_00"
    write_release(folder, name="data.ckpt", config="args")
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, [0.5, -2.0, 0.25]
    np.savez(folder / "trans_info.npz", T=T, pcd_mean=np.array([[0.1, 0.2, 0.3]]), scene_scale=np.array(0.25))
    scene = read_perfception_checkpoint(folder)
    x = np.array([[1.0, 2.0, 3.0], [-0.5, 4.0, 1.5]])
    unit = 0.25 * (x @ rot.T + T[:3, 3] - [0.1, 0.2, 0.3])  # the authors' normalisation
    assert np.allclose(scene.grid.normalization.to_unit(x), unit, atol=1e-9)
    assert scene.grid.normalization.voxel_size(16) == pytest.approx(2 * 4.0 / 16)


@pytest.mark.parametrize("layout", ["co3d", "scannet"])
@pytest.mark.parametrize("quantize", [True, False])
@pytest.mark.parametrize("with_background", [False, True])
def test_our_scene_round_trips_through_the_release_layout(tmp_path, layout, quantize, with_background):
    scene = our_scene(with_background)
    ckpt = write_perfception_checkpoint(scene, tmp_path, layout, quantize=quantize)
    assert ckpt.name == ("last.ckpt" if layout == "co3d" else "data.ckpt")
    back = read_perfception_checkpoint(tmp_path)
    g, b = scene.grid, back.grid
    assert torch.equal(b.coords, g.coords)
    assert np.allclose(b.normalization.world_to_unit, g.normalization.world_to_unit, atol=1e-12)
    assert torch.allclose(b.density, g.density, rtol=1e-6, atol=1e-5)
    step = ((g.sh.max(0)[0] - g.sh.min(0)[0]) / 255).max().item()
    assert (b.sh - g.sh).abs().max().item() <= (step / 2 + 1e-3 if quantize else 1e-5)
    if with_background:
        # ours is kept beside theirs, as our scene file stores it: no resampling
        bm, sm = back.background_model, quantized_background(scene.background_model)
        assert bm.nlayers == sm.nlayers and torch.equal(bm.density, sm.density) and torch.equal(bm.color, sm.color)
    # without our extra keys, as the authors' tools would see it, the frame comes from trans_info
    raw = torch.load(ckpt, weights_only=False)
    torch.save({k: v for k, v in raw.items() if not k.startswith("perfception_")}, ckpt)
    theirs = read_perfception_checkpoint(tmp_path)  # the resolution now from config.gin / args.txt
    assert torch.equal(theirs.grid.coords, g.coords)
    if layout == "scannet":
        assert np.allclose(theirs.grid.normalization.world_to_unit, g.normalization.world_to_unit, atol=1e-9)
    else:  # CO3D's releases have no frame beside their cube
        assert np.allclose(theirs.grid.normalization.world_to_unit[:3, 3], 0)


def _bad(tmp_path, name, edit):
    folder = tmp_path / name
    write_release(folder)
    path = folder / "last.ckpt"
    ckpt = torch.load(path, weights_only=False)
    edit(ckpt)
    torch.save(ckpt, path)
    return folder


def test_bad_release_checkpoints_are_refused_in_one_line_naming_the_file(tmp_path):
    other = _bad(tmp_path, "other", lambda c: c.update(state_dict={"encoder.weight": torch.zeros(2)}))
    with pytest.raises(InputError, match=r"other/last.ckpt.*not a PeRFception Plenoxel checkpoint"):
        read_perfception_checkpoint(other)
    reso = _bad(tmp_path, "reso", lambda c: c.update(reso_idx=5))
    with pytest.raises(
        InputError, match=r"reso/last.ckpt.*reso_idx 5 is not one of its config's reso list \(\[8, 16\]\)"
    ):
        read_perfception_checkpoint(reso)

    def past(c):
        c["state_dict"]["model.links_idx"][0] = 16**3 + 7

    links = _bad(tmp_path, "links", past)
    with pytest.raises(
        InputError,
        match=r"links/last.ckpt.*links voxel 4,103, past the 16\^3 grid "
        r"that reso_idx 1 of its config's reso list gives",
    ):
        read_perfception_checkpoint(links)
    cut = tmp_path / "cut"
    write_release(cut)
    data = (cut / "last.ckpt").read_bytes()
    (cut / "last.ckpt").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut/last.ckpt.*cannot be read as a PeRFception checkpoint"):
        read_perfception_checkpoint(cut)
    # without a config, a CO3D folder (last.ckpt) is at the CO3D release's resolution for its reso_idx
    (tmp_path / "noconf").mkdir()
    write_release(tmp_path / "noconf", config=None)
    assert read_perfception_checkpoint(tmp_path / "noconf").grid.resolution == 256  # reso_idx 1: 128^3 -> 256^3

    def bare(c):
        del c["reso_idx"]

    (tmp_path / "noconf" / "last.ckpt").rename(tmp_path / "noconf" / "grid.ckpt")
    raw = torch.load(tmp_path / "noconf" / "grid.ckpt", weights_only=False)
    bare(raw)
    torch.save(raw, tmp_path / "noconf" / "grid.ckpt")
    with pytest.raises(
        InputError, match=r"noconf: cannot tell the grid's resolution: no reso_idx .* fit 128\^3, 256\^3"
    ):
        read_perfception_checkpoint(tmp_path / "noconf" / "grid.ckpt")


def test_a_box_scene_is_refused_by_the_release_writer_in_one_line(tmp_path):
    """PeRFception's checkpoints are cubes: a box (from a svox2 grid with a
    per-axis radius) is refused, pointing at --to svox2, and nothing is written."""
    out = tmp_path / "release"
    with pytest.raises(InputError, match=r"release.*box grid \(half extents \[1.7, 0.9, 1.2\]\).*--to svox2"):
        write_perfception_checkpoint(our_scene(False, box=True), out, "co3d")
    assert not out.exists() or not any(out.iterdir())
