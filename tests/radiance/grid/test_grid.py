import numpy as np
import pytest
import torch

from perfception.geometry.normalization import Normalization
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid


def linear_grid(r=8):
    idx = torch.arange(r)
    coords = torch.stack(torch.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    grid = PlenoxelGrid.from_coords(r, coords.numpy(), Normalization(np.array([0.5, -1.0, 2.0]), 2.0))
    c = grid.coords.double()
    dens = (1 + c[:, 0] + 2 * c[:, 1] - 0.5 * c[:, 2]).float()
    sh = torch.zeros(grid.num_voxels, 27)
    sh[:, 0] = c[:, 2].float()
    return grid.with_data(dens, sh)


def test_trilinear_is_exact_on_linear_fields_and_empty_corners_read_zero():
    grid = linear_grid()
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(200, 3, generator=g) * 7
    sig, sh = grid.interpolate(pos)
    torch.testing.assert_close(sig, 1 + pos[:, 0] + 2 * pos[:, 1] - 0.5 * pos[:, 2], atol=1e-4, rtol=0)
    torch.testing.assert_close(sh[:, 0], pos[:, 2], atol=1e-5, rtol=0)
    # Clamping: beyond the outer centres the border value repeats.
    s2, _ = grid.interpolate(torch.tensor([[-0.4, 0.0, 0.0], [7.4, 7.0, 7.0]]))
    torch.testing.assert_close(s2, torch.tensor([1.0, 1 + 7 + 14 - 3.5]))
    # Drop one voxel: its weight now reads 0.
    keep = ~((grid.coords == torch.tensor([3, 3, 3])).all(1))
    holey = grid.select(keep)
    s3, _ = holey.interpolate(torch.tensor([[3.0, 3.0, 3.0], [3.5, 3.0, 3.0]]))
    assert s3[0] == 0 and abs(float(s3[1]) - 0.5 * (1 + 4 + 6 - 1.5)) < 1e-4


def test_world_grid_round_trip():
    grid = linear_grid()
    w2g = grid.world_to_grid
    world = grid.normalization.to_world(np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    g = world @ w2g[:3, :3].T + w2g[:3, 3]
    np.testing.assert_allclose(
        g, [[-0.5] * 3, [7.5] * 3]
    )  # the cube's faces are half a voxel outside the outer centres


def test_cell_and_block_occupancy_match_brute_force():
    g = torch.Generator().manual_seed(1)
    r = 20
    coords = torch.randint(0, r, (60, 3), generator=g).unique(dim=0)
    grid = PlenoxelGrid.from_coords(r, coords.numpy(), Normalization(np.zeros(3), 1.0))
    occ = np.zeros((r, r, r), bool)
    occ[tuple(coords.numpy().T)] = True
    cells = grid.cell_occupancy().numpy().astype(bool)
    for _ in range(300):
        c = np.random.default_rng(int(torch.randint(0, 10**6, (1,), generator=g))).integers(0, r - 1, 3)
        expect = occ[c[0] : c[0] + 2, c[1] : c[1] + 2, c[2] : c[2] + 2].any()
        assert cells[tuple(c)] == expect
    blocks = grid.block_occupancy().numpy().astype(bool)
    for b in np.argwhere(np.ones_like(blocks)):
        sl = tuple(slice(8 * v, 8 * v + 8) for v in b)
        assert blocks[tuple(b)] == cells[sl].any()


def test_resample_to_twice_the_resolution_keeps_the_field():
    grid = linear_grid(6)
    up = grid.resample(12, threshold=None, dilate=0)
    assert up.resolution == 12 and up.num_voxels == 12**3
    # Same world point, same value (inside the region both grids interpolate).
    g = torch.Generator().manual_seed(2)
    unit = torch.rand(100, 3, generator=g) * 1.2 - 0.6
    p_old = (unit + 1) * 6 / 2 - 0.5
    p_new = (unit + 1) * 12 / 2 - 0.5
    torch.testing.assert_close(up.interpolate(p_new)[0], grid.interpolate(p_old)[0], atol=1e-4, rtol=0)


def test_prune_keeps_dense_voxels_and_their_neighbourhood():
    r = 16
    idx = torch.arange(r)
    coords = torch.stack(torch.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    grid = PlenoxelGrid.from_coords(r, coords.numpy(), Normalization(np.zeros(3), 1.0), density=0.0)
    hot = (grid.coords == torch.tensor([8, 8, 8])).all(1)
    grid.density[hot] = 50.0
    pruned = grid.prune(5.0, dilate=1)
    assert pruned.num_voxels == 27
    assert set(map(tuple, pruned.coords.tolist())) == {
        (8 + i, 8 + j, 8 + k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
    }
    assert float(pruned.density.max()) == 50.0


def test_thresholded_upsample_in_chunks_matches_a_dense_reference():
    # A sparse random grid, upsampled with a threshold and a dilation in tiny
    # chunks, against the definition done densely: every new voxel whose centre
    # lies in an old voxel's cube and whose interpolated density reaches the
    # threshold, dilated by 3x3x3, each kept voxel taking the interpolated values.
    from perfception.geometry.occupancy import dilate_dense

    g = torch.Generator().manual_seed(7)
    r = 10
    coords = torch.randint(0, r, (300, 3), generator=g).unique(dim=0)
    grid = PlenoxelGrid.from_coords(r, coords.numpy(), Normalization(np.zeros(3), 1.0))
    grid = grid.with_data(torch.rand(grid.num_voxels, generator=g) * 40, torch.randn(grid.num_voxels, 27, generator=g))
    up = grid.resample(2 * r, threshold=15.0, dilate=1, chunk=37)
    idx = np.arange(2 * r)
    new = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    pos = torch.from_numpy((new + 0.5) / 2 - 0.5).float()
    sig, sh = grid.interpolate(pos)
    inside = torch.zeros(r, r, r, dtype=torch.bool)
    inside[tuple(coords.T)] = True
    parent = np.clip(np.floor(new / 2).astype(int), 0, r - 1)
    candidate = inside[tuple(torch.from_numpy(parent).T)].numpy()
    occ = (candidate & (sig.numpy() >= 15.0)).reshape(2 * r, 2 * r, 2 * r)
    expect = np.argwhere(dilate_dense(occ, 1))
    assert 0 < len(expect) < len(new)
    np.testing.assert_array_equal(up.coords.numpy(), expect)
    flat = (expect[:, 0] * 2 * r + expect[:, 1]) * 2 * r + expect[:, 2]
    torch.testing.assert_close(up.density, sig[flat], rtol=0, atol=1e-5)
    torch.testing.assert_close(up.sh, sh[flat], rtol=0, atol=1e-5)


def test_from_coords_sorts_rows_and_never_shares_the_callers_tensors():
    coords = np.array([[2, 0, 1], [0, 1, 0], [1, 1, 1]])
    dens = torch.tensor([3.0, 1.0, 2.0])
    sh = torch.arange(81, dtype=torch.float32).reshape(3, 27)
    grid = PlenoxelGrid.from_coords(3, coords, Normalization(np.zeros(3), 1.0), dens=dens, sh=sh)
    assert grid.coords.tolist() == [[0, 1, 0], [1, 1, 1], [2, 0, 1]]
    # np.argwhere's column-major coordinates come out row-major (the kernels read rows)
    column_major = PlenoxelGrid.from_coords(3, np.argwhere(np.ones((3, 3, 3))), grid.normalization)
    assert column_major.coords.is_contiguous() and grid.resample(6).coords.is_contiguous()
    # select keeps the row order (the scene file writes rows as they are)
    picked = grid.select(torch.tensor([True, False, True]))
    assert picked.coords.tolist() == [[0, 1, 0], [2, 0, 1]] and picked.density.tolist() == [1.0, 3.0]
    assert int(picked.links[2, 0, 1]) == 1 and int(picked.links[1, 1, 1]) == -1
    assert grid.density.tolist() == [1.0, 2.0, 3.0] and grid.sh[0, 0] == 27.0
    assert int(grid.links[2, 0, 1]) == 2 and int(grid.links[0, 0, 0]) == -1
    in_order = PlenoxelGrid.from_coords(3, grid.coords.numpy(), grid.normalization, dens=dens, sh=sh)
    in_order.density += 1
    in_order.sh += 1
    assert dens.tolist() == [3.0, 1.0, 2.0] and float(sh[0, 0]) == 0.0
    with pytest.raises(ValueError, match="repeat"):
        PlenoxelGrid.from_coords(3, np.array([[1, 1, 1], [0, 0, 0], [1, 1, 1]]), grid.normalization)
