import numpy as np
import torch

from perfception.geometry.depth_init.normalization import Normalization
from perfception.radiance.grid import PlenoxelGrid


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
