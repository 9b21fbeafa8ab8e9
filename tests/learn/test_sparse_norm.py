"""Batch norm + residual + ReLU: the fused kernel against PyTorch's ops."""

from __future__ import annotations

import pytest
import torch

from perfception.learn.sparse import SparseBatchNorm, SparseTensor
from perfception.learn.sparse._kernel import batch_norm_act as kernel_norm_act

pytestmark = pytest.mark.kernel


def _tensors(n: int, c: int, dtype, offset: float = 0.0, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    coords = torch.randint(0, 50, (n, 4), generator=g, dtype=torch.int32)
    coords[:, 0] = 0
    coords = torch.unique(coords, dim=0)
    n = len(coords)
    x = SparseTensor.from_coords(coords, offset + 3 * torch.randn(n, c, generator=g, dtype=dtype))
    r = x.replace(torch.randn(n, c, generator=g, dtype=dtype))
    return x, r, torch.randn(n, c, generator=g, dtype=dtype)


def _run(bn: SparseBatchNorm, x: SparseTensor, r: SparseTensor | None, gy: torch.Tensor):
    xf = x.feats.clone().requires_grad_(True)
    rf = None if r is None else r.feats.clone().requires_grad_(True)
    y = bn(x.replace(xf), None if r is None else r.replace(rf)).feats
    y.backward(gy)
    grads = [xf.grad, bn.weight.grad, bn.bias.grad] + ([] if r is None else [rf.grad])
    return y.detach(), grads, (bn.running_mean.clone(), bn.running_var.clone(), int(bn.num_batches_tracked))


@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("momentum", [0.1, None])
def test_the_kernel_gives_pytorchs_outputs_gradients_and_running_statistics(relu, residual, momentum):
    x, r, gy = _tensors(3000, 19, torch.float64)
    runs = {}
    for backend in ("kernel", "torch"):
        torch.manual_seed(0)
        bn = SparseBatchNorm(19, momentum=momentum, relu=relu, backend=backend).double()
        with torch.no_grad():
            bn.weight.uniform_(0.5, 2.0)
            bn.bias.uniform_(-1.0, 1.0)
        runs[backend] = _run(bn, x, r if residual else None, gy), bn
    (yk, gk, sk), bn_k = runs["kernel"]
    (yt, gt, st), bn_t = runs["torch"]
    assert relu == bool((yt == 0).any())  # the ReLU does clip here (and only with relu)
    torch.testing.assert_close(yk, yt, rtol=1e-12, atol=1e-12)
    for a, b in zip(gk, gt, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(sk[0], st[0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(sk[1], st[1], rtol=1e-12, atol=1e-12)
    assert sk[2] == st[2] == 1
    # eval mode: the running statistics on both
    bn_k.eval(), bn_t.eval()
    with torch.no_grad():
        torch.testing.assert_close(bn_k(x, r if residual else None).feats, bn_t(x, r if residual else None).feats)


def test_float32_features_far_from_zero_keep_their_precision():
    """Sums in double: features at 1000 +- 3 in float32 come out as the
    float64 computation's, to float32 rounding. (PyTorch's float32 path is
    off by 9e-4 in y and by a third in dx here.)"""
    x, r, gy = _tensors(20000, 8, torch.float32, offset=1000.0, seed=1)
    yk, gk, sk = _run(SparseBatchNorm(8, relu=True, backend="kernel"), x, r, gy)
    as64 = [x.replace(x.feats.double()), r.replace(r.feats.double())]
    y64, g64, s64 = _run(SparseBatchNorm(8, relu=True, backend="torch").double(), *as64, gy.double())
    assert (yk.double() - y64).abs().max() < 1e-4
    assert (sk[1].double() - s64[1]).abs().max() < 1e-6 * s64[1].abs().max()
    for a, b in zip(gk, g64, strict=True):
        assert (a.double() - b).abs().max() <= 1e-5 * b.abs().max()


def test_the_kernels_gradients_pass_gradcheck():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(13, 4, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.rand(4, generator=g, dtype=torch.float64).add(0.5).requires_grad_(True)
    b = torch.randn(4, generator=g, dtype=torch.float64, requires_grad=True)
    r = torch.randn(13, 4, generator=g, dtype=torch.float64, requires_grad=True)
    for relu in (True, False):
        with_r = lambda *a, relu=relu: kernel_norm_act(*a, relu, 1e-5)[0]  # noqa: E731
        without_r = lambda *a, relu=relu: kernel_norm_act(*a, None, relu, 1e-5)[0]  # noqa: E731
        assert torch.autograd.gradcheck(with_r, (x, w, b, r))
        assert torch.autograd.gradcheck(without_r, (x, w, b))


def test_a_residual_on_other_sites_is_refused():
    x, _, _ = _tensors(50, 3, torch.float32)
    other, _, _ = _tensors(50, 3, torch.float32, seed=5)
    with pytest.raises(ValueError, match="same coordinate set"):
        SparseBatchNorm(3, relu=True)(x, other)
