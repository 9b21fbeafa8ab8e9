"""The sparse ops' backend seam: :mod:`perfception.learn.sparse._kernel` and
:mod:`perfception.learn.sparse._torch_impl` have the same ops with the same
signatures, and on each backend (the ``backend`` fixture) every op gives
what the PyTorch path gives."""

from __future__ import annotations

import inspect

import torch

from perfception.learn.models import res16unet
from perfception.learn.sparse import SparseTensor, _kernel, _torch_impl  # the seam modules themselves
from perfception.learn.sparse.backend import Backend, use_backend
from tests.learn.test_sparse_conv import every_map_kind

OPS = ("conv_forward", "conv_backward", "batch_norm_act")


def test_both_sides_of_the_seam_have_every_op_with_one_signature():
    for name in OPS:
        sig = [inspect.signature(getattr(m, name)).parameters for m in (_kernel, _torch_impl)]
        assert [(p.name, p.kind) for p in sig[0].values()] == [(p.name, p.kind) for p in sig[1].values()], name
    public = {
        n
        for n, v in vars(_torch_impl).items()
        if not n.startswith("_") and inspect.isfunction(v) and v.__module__ == _torch_impl.__name__
    }
    assert public == set(OPS)


def test_every_op_matches_the_pytorch_path(backend):
    g = torch.Generator().manual_seed(11)
    for name, kmap in every_map_kind():
        x = torch.randn(kmap.n_in, 5, generator=g, dtype=torch.float64)
        w = torch.randn(kmap.volume, 5, 7, generator=g, dtype=torch.float64)
        go = torch.randn(kmap.n_out, 7, generator=g, dtype=torch.float64)
        ops = Backend.of(backend, x).ops
        torch.testing.assert_close(ops.conv_forward(x, w, kmap), _torch_impl.conv_forward(x, w, kmap), msg=name)
        for a, b in zip(
            ops.conv_backward(x, w, kmap, go, True, True), _torch_impl.conv_backward(x, w, kmap, go, True, True)
        ):
            torch.testing.assert_close(a, b, msg=name)
    x = (torch.randn(40, 6, generator=g, dtype=torch.float64) * 3 + 1).requires_grad_(True)
    r = torch.randn(40, 6, generator=g, dtype=torch.float64, requires_grad=True)
    wb = [torch.rand(6, generator=g, dtype=torch.float64).add(0.5).requires_grad_(True) for _ in range(2)]
    outs = []
    for impl in (Backend.of(backend, x).ops, _torch_impl):
        for t in (x, r, *wb):
            t.grad = None
        y, mean, var = impl.batch_norm_act(x, wb[0], wb[1], r, True, 1e-5)
        (y * torch.arange(6, dtype=y.dtype)).sum().backward()
        outs.append((y.detach(), mean, var, x.grad.clone(), r.grad.clone(), wb[0].grad.clone(), wb[1].grad.clone()))
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b)


def test_a_whole_network_runs_on_the_backend_set_on_it(backend):
    coords = torch.nonzero(torch.rand(1, 12, 12, 12, generator=torch.Generator().manual_seed(12)) < 0.2).int()
    net = use_backend(res16unet("Res16UNet14A", 3, 4), backend).eval()
    assert {m.backend for m in net.modules() if hasattr(m, "backend")} == {backend}
    feats = torch.randn(len(coords), 3, generator=torch.Generator().manual_seed(13))
    got = net(SparseTensor.from_coords(coords, feats)).feats
    want = use_backend(net, "torch")(SparseTensor.from_coords(coords, feats)).feats
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
