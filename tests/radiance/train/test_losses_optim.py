import math

import pytest
import torch

from perfception.radiance.config import LRSchedule
from perfception.radiance.train.losses import add_tv_grad_, add_tv_grads_, tv_loss
from perfception.radiance.train.optim import RMSProp, rmsprop_step_rows
from tests.radiance.helpers import random_grid


def test_tv_gradient_is_the_gradient_of_tv_loss():
    grid = random_grid(r=12, fill=0.5, seed=2)
    rows = torch.randint(0, grid.num_voxels, (40,), generator=torch.Generator().manual_seed(3)).unique()
    for values in (grid.density[:, None].double(), grid.sh.double()):
        v = values.clone().requires_grad_(True)
        tv_loss(grid, v, rows, 7.0).backward()
        grad = torch.zeros_like(values)
        add_tv_grad_(grid, values, grad, 1.0, rows, 7.0)
        torch.testing.assert_close(grad, v.grad, rtol=1e-9, atol=1e-12)


@pytest.mark.kernel
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fused_tv_matches_the_pytorch_path(dtype):
    grid = random_grid(r=12, fill=0.5, seed=5)
    grid = grid.with_data(grid.density.to(dtype), grid.sh.to(dtype))
    rows = torch.randint(
        0, grid.num_voxels, (120,), generator=torch.Generator().manual_seed(6)
    )  # with repeats, as drawn
    gd, gs = torch.rand(grid.num_voxels, dtype=dtype), torch.rand(grid.num_voxels, 27, dtype=dtype)
    before = gd.clone()
    want_d, want_s = gd.clone(), gs.clone()
    t1 = add_tv_grad_(grid, grid.density[:, None], want_d[:, None], 0.3, rows, 7.0)
    t2 = add_tv_grad_(grid, grid.sh, want_s, 0.02, rows, 7.0)
    got = add_tv_grads_(grid, gd, gs, weight_density=0.3, weight_sh=0.02, base_rows=rows, norm=7.0)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(gd, want_d, **tol)
    torch.testing.assert_close(gs, want_s, **tol)
    assert sorted(got.tolist()) == sorted(t1.tolist()) and torch.equal(t1, t2)  # base rows and their neighbours
    assert (gd - before).abs().max() > 1e-3  # the TV gradient was added
    with pytest.raises(RuntimeError, match="base rows"):
        add_tv_grads_(
            grid, gd, gs, weight_density=0.3, weight_sh=0.02, base_rows=torch.tensor([grid.num_voxels]), norm=7.0
        )


def test_tv_of_a_constant_field_is_flat_inside():
    grid = random_grid(r=10, fill=1.0, seed=4)
    vals = torch.ones(grid.num_voxels, 1, dtype=torch.float64)
    inner = torch.nonzero((grid.coords < 9).all(1)).squeeze(1)
    grad = torch.zeros_like(vals)
    add_tv_grad_(grid, vals, grad, 1.0, inner)
    assert grad.abs().max() < 1e-3  # sqrt(1e-9 + 0): no pull anywhere


def test_learning_rate_schedule_follows_svox2():
    s = LRSchedule(30.0, 0.05, 1000, 100, 0.01)
    assert s(0) == pytest.approx(0.3)  # delayed start
    assert s(100) == pytest.approx(math.exp(math.log(30) * 0.9 + math.log(0.05) * 0.1))
    assert s(1000) == pytest.approx(0.05) and s(5000) == pytest.approx(0.05)
    assert s(50) == pytest.approx(
        (0.01 + 0.99 * math.sin(math.pi / 4)) * math.exp(math.log(30) * 0.95 + math.log(0.05) * 0.05)
    )


def test_rmsprop_updates_only_the_given_rows_and_matches_the_formula():
    g = torch.Generator().manual_seed(5)
    n = 50
    dens, sh = torch.rand(n, generator=g), torch.rand(n, 27, generator=g)
    gd, gs = torch.randn(n, generator=g), torch.randn(n, 27, generator=g)
    gd[:10] = 0
    gs[:10] = 0
    gs[10:20] = 0  # density only: still touched
    od, osh = RMSProp(dens), RMSProp(sh)
    od.avg_sq += 0.5
    osh.avg_sq += 0.25
    d0, s0 = dens.clone(), sh.clone()
    rmsprop_step_rows(torch.arange(10, n), dens, gd, od, sh, gs, osh, lr_density=0.3, lr_sh=0.01)
    torch.testing.assert_close(dens[:10], d0[:10])
    a = 0.95 * 0.5 + 0.05 * gd[10:] ** 2
    torch.testing.assert_close(dens[10:], d0[10:] - 0.3 * gd[10:] / (a.sqrt() + 1e-8))
    a_s = 0.95 * 0.25 + 0.05 * gs[20:] ** 2
    torch.testing.assert_close(sh[20:], s0[20:] - 0.01 * gs[20:] / (a_s.sqrt() + 1e-8))
    torch.testing.assert_close(osh.avg_sq[:10], torch.full((10, 27), 0.25))


@pytest.mark.kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_rmsprop_matches_the_pytorch_path_on_the_same_rows(dtype):
    g = torch.Generator().manual_seed(7)
    n = 3000
    rows = torch.randperm(n, generator=g)[:1200].sort().values
    dens, sh = torch.rand(n, generator=g, dtype=dtype), torch.rand(n, 27, generator=g, dtype=dtype)
    gd, gs = torch.randn(n, generator=g, dtype=dtype), torch.randn(n, 27, generator=g, dtype=dtype)
    states = []
    for backend in ("auto", "torch"):
        d, s = dens.clone(), sh.clone()
        od, osh = RMSProp(d), RMSProp(s)
        od.avg_sq += 0.5
        osh.avg_sq += 0.25
        for _ in range(3):  # the running averages carry over
            rmsprop_step_rows(rows, d, gd, od, s, gs, osh, lr_density=0.3, lr_sh=0.01, backend=backend)
        states.append((d, s, od.avg_sq, osh.avg_sq))
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-6)
    for fused, plain in zip(*states):
        torch.testing.assert_close(fused, plain, **tol)
    assert not torch.equal(states[0][0], dens)
    with pytest.raises(RuntimeError, match=r"rows must lie in \[0, N\)"):
        rmsprop_step_rows(torch.tensor([n]), dens, gd, RMSProp(dens), sh, gs, RMSProp(sh), lr_density=0.3, lr_sh=0.01)
