"""The sparse convolution engine against dense conv3d, gradcheck and Open3D-ML."""

import pytest
import torch
import torch.nn.functional as F

from perfception.learn.sparse import (
    CoordinateManager,
    SparseConv3d,
    SparseConvFunction,
    SparseTensor,
    kernel_offsets,
)
from perfception.learn.sparse.functional.conv import conv_backward, conv_forward
from perfception.learn.sparse.kernel_map import submanifold_map

D = 8


def random_sites(seed=0, batch=2, p=0.3):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(batch, D, D, D, generator=g) < p
    return torch.nonzero(occ).int()


def to_dense(coords, feats, size=D, stride=1):
    c = coords.long()
    out = torch.zeros(int(c[:, 0].max()) + 1, feats.shape[1], size, size, size, dtype=feats.dtype)
    out[c[:, 0], :, c[:, 1] // stride, c[:, 2] // stride, c[:, 3] // stride] = feats
    return out


def at(dense, coords, stride=1):
    c = coords.long()
    return dense[c[:, 0], :, c[:, 1] // stride, c[:, 2] // stride, c[:, 3] // stride]


def ours_from_dense_weight(w):
    """conv3d weight (C_out, C_in, k, k, k) -> our (k^3, C_in, C_out)."""
    k = w.shape[-1]
    return w.permute(2, 3, 4, 1, 0).reshape(k**3, w.shape[1], w.shape[0])


def conv_with_dense_weight(c_in, c_out, kernel_size, stride=1):
    """A float64 SparseConv3d and the conv3d weight (C_out, C_in, k, k, k) it holds."""
    conv = SparseConv3d(c_in, c_out, kernel_size, stride).double()
    w = torch.randn(c_out, c_in, kernel_size, kernel_size, kernel_size, dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        conv.weight.copy_(ours_from_dense_weight(w))
    return conv, w


def check_grads(
    sparse_out, dense_out, sites_out, stride_out, feats, dense_in, sites_in, stride_in, weight_ours, weight_dense
):
    """Backpropagate the same random cotangent through both and compare the
    gradients of the input features and of the weights."""
    g = torch.randn(sparse_out.shape, dtype=torch.float64)
    (sparse_out * g).sum().backward()
    (at(dense_out, sites_out, stride_out) * g).sum().backward()
    torch.testing.assert_close(feats.grad, at(dense_in.grad, sites_in, stride_in), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(weight_ours.grad, ours_from_dense_weight(weight_dense.grad), rtol=1e-10, atol=1e-10)


def make_input(coords, c_in, stride_in=1, size=D, seed=1):
    torch.manual_seed(seed)
    feats = torch.randn(len(coords), c_in, dtype=torch.float64, requires_grad=True)
    dense = to_dense(coords, feats.detach(), size, stride_in).requires_grad_(True)
    return feats, dense


# (19, 37): wide enough for the C++ kernel's vector tiles and their tails.
@pytest.mark.parametrize("c_in,c_out", [(3, 5), (1, 1), (19, 37)])
def test_submanifold_matches_dense_conv3d(c_in, c_out):
    coords = random_sites()
    feats, dense = make_input(coords, c_in)
    x = SparseTensor.from_coords(coords, feats)
    conv, w = conv_with_dense_weight(c_in, c_out, 3)
    y = conv(x)
    ref = F.conv3d(dense, w, padding=1)
    torch.testing.assert_close(y.feats, at(ref, coords), rtol=1e-12, atol=1e-12)
    assert y.coords is x.coords
    check_grads(y.feats, ref, coords, 1, feats, dense, coords, 1, conv.weight, w)


@pytest.mark.parametrize("kernel, seed, c_in, c_out", [(2, 2, 4, 6), (3, 3, 2, 3)], ids=["kernel2", "kernel3"])
def test_strided_conv_matches_dense(kernel, seed, c_in, c_out):
    """Kernel 2 (each fine voxel feeds its parent) and kernel 3 (centred on
    the coarse voxel: dense padding 1) against the dense stride-2 conv3d."""
    coords = random_sites(seed)
    feats, dense = make_input(coords, c_in)
    x = SparseTensor.from_coords(coords, feats)
    conv, w = conv_with_dense_weight(c_in, c_out, kernel, 2)
    y = conv(x)
    assert y.stride == 2
    ref = F.conv3d(dense, w, stride=2, padding=1 if kernel == 3 else 0)
    torch.testing.assert_close(y.feats, at(ref, y.C, 2), rtol=1e-12, atol=1e-12)
    check_grads(y.feats, ref, y.C, 2, feats, dense, coords, 1, conv.weight, w)


def test_submanifold_at_stride_2_uses_dilated_offsets():
    coords = random_sites(4, p=0.5)
    x = SparseTensor.from_coords(coords, torch.randn(len(coords), 2, dtype=torch.float64))
    down = SparseConv3d(2, 3, 2, 2).double()(x)
    feats = down.feats.detach().clone().requires_grad_(True)
    coarse = down.replace(feats)
    conv, w = conv_with_dense_weight(3, 4, 3)
    y = conv(coarse)
    dense = to_dense(down.C, feats.detach(), D // 2, 2).requires_grad_(True)
    ref = F.conv3d(dense, w, padding=1)
    torch.testing.assert_close(y.feats, at(ref, down.C, 2), rtol=1e-12, atol=1e-12)
    check_grads(y.feats, ref, down.C, 2, feats, dense, down.C, 2, conv.weight, w)


def test_transposed_returns_exactly_the_finer_sites_and_matches_dense():
    coords = random_sites(5)
    x = SparseTensor.from_coords(coords, torch.randn(len(coords), 2, dtype=torch.float64))
    down = SparseConv3d(2, 3, 2, 2).double()(x)
    feats = down.feats.detach().clone().requires_grad_(True)
    up = SparseConv3d(3, 4, 2, 2, transposed=True).double()
    wt = torch.randn(
        3, 4, 2, 2, 2, dtype=torch.float64, requires_grad=True
    )  # conv_transpose3d layout (C_in, C_out, k, k, k)
    with torch.no_grad():
        up.weight.copy_(wt.permute(2, 3, 4, 0, 1).reshape(8, 3, 4))
    y = up(down.replace(feats))
    assert y.coords is x.coords and y.stride == 1
    dense = to_dense(down.C, feats.detach(), D // 2, 2).requires_grad_(True)
    ref = F.conv_transpose3d(dense, wt, stride=2)
    torch.testing.assert_close(y.feats, at(ref, coords), rtol=1e-12, atol=1e-12)
    g = torch.randn(y.feats.shape, dtype=torch.float64)
    (y.feats * g).sum().backward()
    (at(ref, coords) * g).sum().backward()
    torch.testing.assert_close(feats.grad, at(dense.grad, down.C, 2), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(up.weight.grad, wt.grad.permute(2, 3, 4, 0, 1).reshape(8, 3, 4), rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_gradcheck_of_the_custom_function(backend):
    coords = random_sites(6, batch=1, p=0.15)[:40]
    m = CoordinateManager()
    cs = m.add(coords)
    kmap = submanifold_map(cs)
    feats = torch.randn(len(coords), 2, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(27, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: SparseConvFunction.apply(f, w, kmap, backend), (feats, weight))
    coarse, _ = m.downsample(cs)
    kmap2 = m.strided_map(cs, coarse, 2)
    w2 = torch.randn(8, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: SparseConvFunction.apply(f, w, kmap2, backend), (feats, w2))
    f3 = torch.randn(len(coarse), 3, dtype=torch.float64, requires_grad=True)
    w3 = torch.randn(8, 3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: SparseConvFunction.apply(f, w, kmap2.transposed(), backend), (f3, w3))


def test_kernel_maps_are_built_once_per_forward():
    coords = random_sites(7)
    x = SparseTensor.from_coords(coords, torch.randn(len(coords), 2))
    a, b = SparseConv3d(2, 2, 3), SparseConv3d(2, 2, 3)
    b(a(x))
    assert x.manager.num_maps == 1


def test_kernel_offset_order():
    offs = kernel_offsets(3)
    assert offs[0].tolist() == [-1, -1, -1] and offs[1].tolist() == [-1, -1, 0] and offs[13].tolist() == [0, 0, 0]
    assert kernel_offsets(2)[1].tolist() == [0, 0, 1] and kernel_offsets(2)[4].tolist() == [1, 0, 0]


def every_map_kind():
    """(name, kernel map) for each kind of convolution on one random scene."""
    coords = random_sites(8, batch=2, p=0.4)
    m = CoordinateManager()
    fine = m.add(coords)
    coarse, _ = m.downsample(fine)
    return [
        ("submanifold", m.submanifold_map(fine, 3)),
        ("stride-2 kernel 2", m.strided_map(fine, coarse, 2)),
        ("stride-2 kernel 3", m.strided_map(fine, coarse, 3)),
        ("transposed kernel 2", m.transposed_map(coarse, fine, 2)),
        ("submanifold at stride 2", m.submanifold_map(coarse, 3)),
    ]


@pytest.mark.kernel
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-11), (torch.float32, 2e-5)])
@pytest.mark.parametrize("c_in,c_out", [(37, 19), (16, 64), (2, 33)])
def test_kernel_matches_the_torch_path(dtype, tol, c_in, c_out):
    """The fused kernel and index_select/mm/index_add_ compute the same sums,
    for every map kind and channel counts that hit vector tiles and tails."""
    g = torch.Generator().manual_seed(c_in * 100 + c_out)
    for name, kmap in every_map_kind():
        x = torch.randn(kmap.n_in, c_in, generator=g, dtype=dtype)
        w = torch.randn(kmap.volume, c_in, c_out, generator=g, dtype=dtype)
        go = torch.randn(kmap.n_out, c_out, generator=g, dtype=dtype)
        ref = (conv_forward(x, w, kmap, "torch"),) + conv_backward(x, w, kmap, go, True, True, "torch")
        got = (conv_forward(x, w, kmap, "kernel"),) + conv_backward(x, w, kmap, go, True, True, "kernel")
        for what, a, b in zip(("forward", "input grad", "weight grad"), got, ref):
            scale = b.abs().max().clamp(min=1)
            assert (a - b).abs().max() <= tol * scale, f"{name}: {what} differs"


@pytest.mark.kernel
def test_kernel_backend_refuses_what_it_cannot_run():
    kmap = every_map_kind()[0][1]
    with pytest.raises(ValueError, match="float32/float64"):
        conv_forward(
            torch.ones(kmap.n_in, 2, dtype=torch.float16), torch.ones(27, 2, 2, dtype=torch.float16), kmap, "kernel"
        )
    with pytest.raises(ValueError, match="unknown backend"):
        conv_forward(torch.ones(kmap.n_in, 2), torch.ones(27, 2, 2), kmap, "cuda-please")
