"""Same outputs as Open3D-ML's SparseConv / SparseConvTranspose with the weights mapped.

Open3D-ML keeps kernels as [z, y, x, C_in, C_out] over positions at voxel
centres; ours are (K, C_in, C_out) with x slowest (see kernel_map.py).
"""

import pytest
import torch

ml3d = pytest.importorskip("open3d.ml.torch", reason="Open3D-ML's torch ops are not in this Open3D build")

from perfception.learn.sparse import SparseConv3d, SparseTensor  # noqa: E402


def to_open3d_kernel(w: torch.Tensor, k: int) -> torch.Tensor:
    """Our (k^3, C_in, C_out) weight -> Open3D-ML's (k, k, k, C_in, C_out) in [z, y, x] order."""
    return w.reshape(k, k, k, w.shape[1], w.shape[2]).permute(2, 1, 0, 3, 4).contiguous()


def sites(seed):
    g = torch.Generator().manual_seed(seed)
    return torch.nonzero(torch.rand(1, 12, 12, 12, generator=g) < 0.25).int()


def test_submanifold_matches_open3d_ml():
    c = sites(0)
    feats = torch.randn(len(c), 4)
    ours = SparseConv3d(4, 5, 3)
    y = ours(SparseTensor.from_coords(c, feats))
    theirs = ml3d.layers.SparseConv(in_channels=4, filters=5, kernel_size=[3, 3, 3], use_bias=False)
    with torch.no_grad():
        theirs.kernel.copy_(to_open3d_kernel(ours.weight, 3))
    pos = c[:, 1:].float() + 0.5
    ref = theirs(feats, pos, pos, 1.0)
    torch.testing.assert_close(y.feats, ref, rtol=1e-4, atol=1e-5)


def test_strided_and_transposed_match_open3d_ml():
    c = sites(1)
    feats = torch.randn(len(c), 3)
    x = SparseTensor.from_coords(c, feats)
    down = SparseConv3d(3, 4, 2, 2)
    y = down(x)
    fine_pos = c[:, 1:].float() + 0.5
    coarse_pos = y.C[:, 1:].float() + 0.5  # Open3D-ML places a block at its first child's centre (its calculate_grid)
    conv = ml3d.layers.SparseConv(in_channels=3, filters=4, kernel_size=[2, 2, 2], use_bias=False)
    with torch.no_grad():
        conv.kernel.copy_(to_open3d_kernel(down.weight, 2))
    torch.testing.assert_close(y.feats, conv(feats, fine_pos, coarse_pos, 1.0), rtol=1e-4, atol=1e-5)

    up = SparseConv3d(4, 2, 2, 2, transposed=True)
    z = up(y)
    tconv = ml3d.layers.SparseConvTranspose(in_channels=4, filters=2, kernel_size=[2, 2, 2], use_bias=False)
    with torch.no_grad():
        tconv.kernel.copy_(to_open3d_kernel(up.weight, 2))
    ref = tconv(y.feats.detach(), coarse_pos, fine_pos, 1.0)
    torch.testing.assert_close(z.feats, ref, rtol=1e-4, atol=1e-5)
