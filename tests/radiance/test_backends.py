"""The backend seam: every op of :mod:`perfception.radiance._kernel` has a twin
in :mod:`perfception.radiance._torch_impl` with the same signature, and on
each backend (the ``backend`` fixture) every op gives what the PyTorch path
gives on the same inputs."""

from __future__ import annotations

import inspect

import pytest
import torch

from perfception.radiance import _kernel, _torch_impl
from perfception.radiance.render.backend import Backend
from perfception.radiance.render.background import Background
from perfception.radiance.train.losses import sample_tv_rows
from perfception.radiance.train.optim import RMSProp
from tests.radiance.helpers import as_double, random_grid, random_rays

#: the ops of the seam: functions, and classes whose methods are the op
OPS = ("render", "render_background", "color_gradients", "add_tv_grads_", "rmsprop_step_rows")
STATEFUL = {"TrainStep": ("__call__", "dirty"), "BackgroundStep": ("render", "backward", "add_tv", "update")}


def _signature(f) -> list:
    return [(p.name, p.kind, p.default) for p in inspect.signature(f).parameters.values()]


def test_both_sides_of_the_seam_have_every_op_with_one_signature():
    for name in OPS:
        assert _signature(getattr(_kernel, name)) == _signature(getattr(_torch_impl, name)), name
    for name, methods in STATEFUL.items():
        for m in methods:
            a, b = getattr(getattr(_kernel, name), m), getattr(getattr(_torch_impl, name), m)
            assert _signature(a) == _signature(b), f"{name}.{m}"
    # nothing else is public on the PyTorch side: an op added to one side only fails here
    public = {
        n
        for n, v in vars(_torch_impl).items()
        if not n.startswith("_") and callable(v) and v.__module__ == _torch_impl.__name__
    }
    assert public == set(OPS) | set(STATEFUL)


def test_a_resolved_backend_is_its_name_and_is_passed_through():
    b = Backend.of("torch")
    assert b == "torch" and Backend.of(b, "cuda") is b and b.ops is _torch_impl
    with pytest.raises(ValueError, match="unknown backend"):
        Backend.of("gpu")


def _close(a, b, what):
    torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9, msg=what)


def test_every_op_matches_the_pytorch_path(backend):
    ops, ref = Backend.of(backend).ops, _torch_impl
    grid = as_double(random_grid(r=8, fill=0.5, seed=3, density_range=(0.0, 30.0)))
    rays, bg = random_rays(grid, n=48, seed=4, dtype=torch.float64)
    target = torch.rand(48, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)

    got, want = ops.render(grid, rays, bg), ref.render(grid, rays, bg)
    _close(got.rgb, want.rgb, "render: colour")
    _close(got.log_transmittance, want.log_transmittance, "render: log T")

    got, want = ops.TrainStep()(grid, rays, target, bg, 1e-3, 1e-2), ref.TrainStep()(grid, rays, target, bg, 1e-3, 1e-2)
    assert got.mse == pytest.approx(want.mse, rel=1e-9)
    _close(got.grad_density, want.grad_density, "step: density gradient")
    _close(got.grad_sh, want.grad_sh, "step: SH gradient")
    # rows: each voxel the step touched once (the kernel's touched rows; the
    # PyTorch path's rows of non-zero gradient, which those must hold)
    assert len(torch.unique(got.rows)) == len(got.rows) and bool(torch.isin(want.rows, got.rows).all())
    outside = torch.ones(grid.num_voxels, dtype=torch.bool)
    outside[got.rows] = False
    assert not bool(got.grad_density[outside].any() or got.grad_sh[outside].any())

    g_rgb = torch.randn(48, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    for a, b in zip(ops.color_gradients(grid, rays, bg, g_rgb), ref.color_gradients(grid, rays, bg, g_rgb)):
        _close(a, b, "dL/dC back to the grid")

    rows = sample_tv_rows(grid, 0.5, torch.Generator().manual_seed(7))
    grads = [(torch.zeros_like(grid.density), torch.zeros_like(grid.sh)) for _ in range(2)]
    for impl, (gd, gs) in zip((ops, ref), grads):
        impl.add_tv_grads_(grid, gd, gs, weight_density=1e-2, weight_sh=1e-1, base_rows=rows, norm=3.0)
    _close(grads[0][0], grads[1][0], "TV: density")
    _close(grads[0][1], grads[1][1], "TV: SH")

    states = []
    for impl in (ops, ref):
        d, s = grid.density.clone(), grid.sh.clone()
        od, osh = RMSProp(d), RMSProp(s)
        touched = torch.arange(0, grid.num_voxels, 3)
        for step in range(2):
            impl.rmsprop_step_rows(
                touched, d, grads[1][0] * (step + 1), od, s, grads[1][1], osh, lr_density=0.5, lr_sh=0.1
            )
        states.append((d, s, od.avg_sq, osh.avg_sq))
    for a, b in zip(*states):
        _close(a, b, "RMSProp on the touched rows")


def test_every_background_op_matches_the_pytorch_path(backend):
    ops, ref = Backend.of(backend).ops, _torch_impl
    g = torch.Generator().manual_seed(8)
    base = Background.empty(3, 4)
    color = torch.randn(base.color.shape, generator=g, dtype=torch.float64)
    density = torch.rand(base.density.shape, generator=g, dtype=torch.float64) * 50
    o = (torch.rand(32, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    d = torch.nn.functional.normalize(torch.randn(32, 3, generator=g, dtype=torch.float64), dim=1)

    outs = []
    for impl in (ops, ref):
        c, s = color.clone().requires_grad_(True), density.clone().requires_grad_(True)
        out = impl.render_background(Background(c, s, base.active.clone(), 0.5), o, d, c, s)
        (out.rgb.sum() + out.log_transmittance.sum()).backward()
        outs.append((out.rgb.detach(), out.log_transmittance.detach(), c.grad, s.grad))
    for a, b in zip(*outs):
        _close(a, b, "background render and its gradients")

    finals = []
    for impl in (ops, ref):
        bg = Background(color.clone(), density.clone(), base.active.clone(), 0.5)
        opt_c, opt_d = RMSProp(bg.color.reshape(-1, 3)), RMSProp(bg.density.reshape(-1))
        step, tv = impl.BackgroundStep(), torch.Generator().manual_seed(9)
        for k in range(2):
            out = step.render(bg, o, d)
            step.backward(out.rgb - 0.25 * k)
            step.add_tv(bg, 1e-3, 2e-3, 0.3, tv)
            step.update(bg, opt_c, opt_d, lr_color=0.1, lr_density=1.0)
        finals.append((bg.color, bg.density, opt_c.avg_sq, opt_d.avg_sq))
    for a, b in zip(*finals):
        _close(a, b, "two background steps")
