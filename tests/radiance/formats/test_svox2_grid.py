"""svox2 grids to our scenes and back, checked against svox2's own renderer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from perfception.errors import InputError
from perfception.radiance.evaluate.metrics import psnr, render_camera
from perfception.radiance.formats.svox2 import read_svox2, write_svox2
from perfception.radiance.render.rays import camera_rays, to_grid_space
from perfception.radiance.render.reference import render_rays_reference
from testkit.svox2_oracle import (
    BOX_RADIUS,
    FOCAL,
    VIEW,
    camera,
    import_svox2,
    our_scene,
    svox2_background_grid,
    svox2_grid,
    svox2_render,
)

W = H = VIEW
F = FOCAL


@pytest.fixture(scope="module")
def svox2():
    return import_svox2()


@pytest.mark.parametrize(("basis_dim", "radius"), [(9, 1.3), (4, 1.3), (9, BOX_RADIUS)])
def test_a_grid_svox2_saved_renders_in_our_three_renderers_as_in_svox2(svox2, tmp_path, basis_dim, radius):
    g = svox2_grid(svox2, basis_dim, radius=radius)
    g.save(str(tmp_path / "grid.npz"))
    scene = read_svox2(tmp_path / "grid.npz")
    assert scene.background_model is None and scene.grid.num_voxels == int((g.links >= 0).sum())
    assert np.allclose(scene.grid.normalization.radii, np.broadcast_to(radius, 3), rtol=1e-6)
    # The conversion is exact, so the renders agree to float32 rounding (100 dB
    # here); 60 dB is asked. On the box, a renderer that stepped every ray one
    # voxel length gives 30.4 dB, one that read the SH at the grid direction
    # 44.6 dB (both tried).
    cam, c2w = camera([0.2, -3.0, 1.0], [0.2, -0.1, 0.05])  # svox2's world is the scene's
    ref = svox2_render(g, c2w, F, W, H, 1.0)
    assert ref.std() > 0.05  # the blob is in view, not a white image
    for backend in ("torch", "kernel"):
        img = render_camera(scene.grid, cam, "white", backend).rgb
        assert psnr(img, ref) >= 60.0, backend
    # the float64 one-ray-at-a-time reference, on every 3rd pixel
    rays = camera_rays(cam, "cpu")
    pick = torch.arange(0, W * H, 3)
    sub = type(rays)(rays.origins[pick], rays.dirs[pick])
    gr = to_grid_space(sub, scene.grid.world_to_grid, scene.grid.resolution)
    out = render_rays_reference(scene.grid, gr, torch.ones(len(pick), 3, dtype=torch.float64))
    img = out.rgb.clamp(0, 1).numpy()
    assert psnr(img.astype(np.float32), ref.reshape(-1, 3)[pick.numpy()]) >= 60.0


@pytest.mark.parametrize(("with_background", "box"), [(False, False), (True, False), (False, True)])
def test_our_scene_written_for_svox2_renders_in_svox2_as_in_ours(svox2, tmp_path, with_background, box):
    scene = our_scene(with_background, box)
    world_to_svox2 = write_svox2(scene, tmp_path / "grid.npz")
    g = svox2.SparseGrid.load(str(tmp_path / "grid.npz"))
    brightness = 0.5 if with_background else 1.0
    for eye in ([0.3, -3.5, 1.0], [2.8, 1.5, -1.2]):
        cam, c2w = camera(eye, scene.grid.normalization.center)
        ref = svox2_render(g, world_to_svox2 @ c2w, F, W, H, brightness)
        ours = render_camera(scene.grid, cam, scene.background_model or "white", "kernel").rgb
        assert ref.std() > 0.05
        assert psnr(ours, ref) >= 40.0, eye
    # and read back, the scene is where it was (the file keeps our world frame)
    back = read_svox2(tmp_path / "grid.npz")
    assert np.allclose(back.grid.normalization.world_to_unit, scene.grid.normalization.world_to_unit, atol=1e-6)
    assert np.allclose(back.grid.world_to_grid, scene.grid.world_to_grid, atol=1e-5)
    assert (
        np.allclose(g.radius.numpy(), scene.grid.normalization.radii, rtol=1e-6)
        and (np.ptp(g.radius.numpy()) > 0) == box
    )
    assert torch.equal(back.grid.coords, scene.grid.coords)
    assert torch.allclose(back.grid.sh, scene.grid.sh, atol=2e-3)  # svox2 stores SH in float16


def test_svox2_background_converts_within_the_samplers_difference(svox2, tmp_path):
    """svox2's MSI reads texels half a texel away from ours and scales the
    optical depth by the ray's length between shells: the conversion keeps
    the picture (figures in radiance/DESIGN.md), not every bit."""
    g = svox2_background_grid(svox2)
    g.save(str(tmp_path / "grid.npz"))
    scene = read_svox2(tmp_path / "grid.npz")
    assert scene.background_model is not None and scene.background_model.nlayers == 8
    cam, c2w = camera([0.0, -2.5, 0.6], [0.0, 0.0, 0.0])
    ref = svox2_render(g, c2w, F, W, H, 0.5)
    ours = render_camera(scene.grid, cam, scene.background_model, "kernel").rgb
    assert psnr(ours, ref) >= 25.0


def test_svox2_grids_we_cannot_hold_are_refused_with_the_reason(svox2, tmp_path):
    svox2_grid(svox2, 9).save(str(tmp_path / "deg2.npz"))
    data = dict(np.load(tmp_path / "deg2.npz"))
    data["sh_data"] = np.zeros((len(data["sh_data"]), 48), np.float16)  # degree 3 (svox2 itself stops at 10)
    np.savez(tmp_path / "deg3.npz", **data)
    with pytest.raises(InputError, match=r"deg3.npz.*16 coefficients a channel \(degree 3\)"):
        read_svox2(tmp_path / "deg3.npz")
    box = svox2.SparseGrid(reso=[8, 8, 12], basis_dim=9, device="cpu")
    box.save(str(tmp_path / "box.npz"))
    with pytest.raises(InputError, match=r"box.npz.*8x8x12 grid; perfception's grids are cubes"):
        read_svox2(tmp_path / "box.npz")
    g = svox2_background_grid(svox2)
    g.radius = torch.tensor(BOX_RADIUS)
    g.save(str(tmp_path / "box_bg.npz"))
    with pytest.raises(InputError, match=r"box_bg.npz.*per-axis radius \[.*\] and a background model"):
        read_svox2(tmp_path / "box_bg.npz")
    data = dict(np.load(tmp_path / "deg2.npz"))
    data["basis_type"] = np.array(255)
    np.savez(tmp_path / "mlp.npz", **data)
    with pytest.raises(InputError, match=r"mlp.npz.*an MLP basis, not spherical harmonics"):
        read_svox2(tmp_path / "mlp.npz")
    data = dict(np.load(tmp_path / "deg2.npz"))
    data["links"] = np.where(data["links"] >= 0, data["links"] + 5, -1).astype(np.int32)
    np.savez(tmp_path / "links.npz", **data)
    with pytest.raises(InputError, match=r"links.npz.*links point at"):
        read_svox2(tmp_path / "links.npz")


def test_rotated_sh_give_the_same_colour_in_the_turned_directions():
    from perfception.radiance.grid.sh import rotate_sh, sh_basis

    rot = Rotation.from_euler("zyx", [33, -71, 12], degrees=True).as_matrix()
    g = torch.Generator().manual_seed(5)
    sh = torch.randn(4, 27, generator=g, dtype=torch.float64)
    d = torch.randn(50, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    before = torch.einsum("ncj,kj->nkc", sh.view(4, 3, 9), sh_basis(d))
    after = torch.einsum("ncj,kj->nkc", rotate_sh(sh, rot).view(4, 3, 9), sh_basis(d @ torch.tensor(rot).T))
    assert torch.allclose(before, after, atol=1e-12)
    assert not torch.allclose(rotate_sh(sh, rot), sh)  # a real turn, not the identity
