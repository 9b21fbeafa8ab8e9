"""The background model (multi-sphere image): the vectorised PyTorch
renderer against the one-ray-at-a-time reference, values and gradients,
and the geometry of its shells."""

import math

import pytest
import torch

from perfception.radiance.render.background import (
    BACKGROUND_DELTA,
    Background,
    background_samples,
    render_background,
    sample_radii,
)
from perfception.radiance.render.reference import render_background_reference


def random_background(seed=0, layers=3, height=4, dtype=torch.float64, density_scale=400.0) -> Background:
    g = torch.Generator().manual_seed(seed)
    bg = Background.empty(layers, height)
    color = torch.randn(layers, height, 2 * height, 3, generator=g, dtype=dtype)
    density = (torch.rand(layers, height, 2 * height, generator=g, dtype=dtype) - 0.2) * density_scale
    return Background(color, density, bg.active.clone(), 0.5)


def random_rays(n=40, seed=1, spread=0.6, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    o = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * 2 * spread
    d = torch.randn(n, 3, generator=g, dtype=dtype)
    return o, d / d.norm(dim=1, keepdim=True)


def test_sample_spheres_are_the_references():
    r = sample_radii(16)
    assert len(r) == 34
    assert r[0] == pytest.approx(34 / 33.5) and r[-1] == pytest.approx(68.0)
    assert bool((r[1:] > r[:-1]).all())
    # evenly spaced in 1/r
    inv = 1 / r
    torch.testing.assert_close(inv[:-1] - inv[1:], torch.full((33,), 1 / 34, dtype=torch.float64))


def test_rays_meet_the_shells_where_they_leave_them():
    o, d = random_rays(20)
    bg = Background.empty(4, 8)
    s = background_samples(o, d, bg)
    radii = sample_radii(4)
    # every valid sample's unit vector and layer coordinate are the ones of a point at radius r on the ray
    for i in range(len(o)):
        for k in torch.nonzero(s.valid[i]).squeeze(1).tolist():
            r = float(radii[k])
            b = float(o[i] @ d[i])
            t = -b + math.sqrt(b * b - float(o[i] @ o[i]) + r * r)
            p = o[i] + t * d[i]
            assert float(p.norm()) == pytest.approx(r)
            lat = math.asin(float(p[2]) / r)
            assert float(s.y[i, k]) == pytest.approx(min(max((0.5 - lat / math.pi) * 8 - 0.5, 0), 7))
    # origins inside the unit sphere: every sphere counts and the weights sum to 1 - 1/r_last
    torch.testing.assert_close(s.dinv.sum(1), 1 - 1 / torch.full((len(o),), float(radii[-1]), dtype=torch.float64))


@pytest.mark.parametrize("scale", [0.0, 50.0, 400.0, 5000.0])
def test_both_background_renderers_match_the_reference(scale, backend):
    bg = random_background(density_scale=scale)
    bg = bg.drop_below(float(bg.density.quantile(0.1)))  # a few dropped texels
    o, d = random_rays(30)
    # some rays start outside the unit sphere, some pointing away from it
    o[:10] *= 3.0
    out = render_background(bg, o, d, backend=backend)
    rgb, log_t = render_background_reference(bg, o, d)
    torch.testing.assert_close(out.rgb, rgb, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out.log_transmittance, log_t, rtol=1e-9, atol=1e-9)
    if scale == 0:
        torch.testing.assert_close(out.rgb, torch.full_like(out.rgb, 0.5))


def test_background_gradients_match_the_reference(backend):
    bg = random_background(layers=2, height=3, density_scale=600.0)
    o, d = random_rays(12, seed=4)
    weights = torch.randn(12, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    grads = []
    for render in (lambda *a: render_background(*a, backend=backend), render_background_reference):
        c = bg.color.clone().requires_grad_(True)
        s = bg.density.clone().requires_grad_(True)
        out = render(bg, o, d, c, s)
        rgb, log_t = (out.rgb, out.log_transmittance) if hasattr(out, "rgb") else out
        ((rgb * weights).sum() + 0.1 * log_t.sum()).backward()
        grads.append((c.grad, s.grad))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(grads[0][1], grads[1][1], rtol=1e-8, atol=1e-10)
    assert grads[0][1].abs().sum() > 0 and grads[0][0].abs().sum() > 0


def test_gradcheck_on_a_tiny_background(backend):
    bg = random_background(layers=2, height=2, density_scale=300.0)
    bg.density.abs_().add_(10.0)  # keep ReLU away from its kink
    o, d = random_rays(6, seed=7)

    def f(color, density):
        out = render_background(bg, o, d, color, density, backend=backend)
        return out.rgb, out.log_transmittance

    assert torch.autograd.gradcheck(
        f, (bg.color.clone().requires_grad_(True), bg.density.clone().requires_grad_(True)), eps=1e-6, atol=1e-6
    )


def test_dropped_texels_read_zero_and_opaque_shells_hide_the_brightness():
    from perfception.radiance.grid.sh import C0

    bg = Background.empty(2, 4, density=1e6)
    bg.color.fill_(0.3 / C0)  # colour 0.8, against the brightness 0.5
    o, d = random_rays(8, seed=2, dtype=torch.float32)
    out = render_background(bg, o, d)
    torch.testing.assert_close(out.rgb, torch.full((8, 3), 0.8), atol=1e-5, rtol=0)
    assert bool((out.log_transmittance < math.log(1e-7)).all())
    dropped = bg.drop_below(1e7)
    assert not bool(dropped.active.any())
    out = render_background(dropped, o, d)
    torch.testing.assert_close(out.rgb, torch.full((8, 3), 0.5))  # only the brightness
    torch.testing.assert_close(out.log_transmittance, torch.zeros(8))
    assert BACKGROUND_DELTA == pytest.approx(1 / 256)


@pytest.mark.parametrize("sparsity,beta", [(0.0, 0.0), (1e-4, 1e-1)])
def test_the_training_step_over_the_background_matches_the_reference(backend, sparsity, beta):
    """Both fast paths (foreground kernel or PyTorch, background PyTorch)
    against autograd through the float64 references of both renderers: the
    gradients of the whole loss w.r.t. every foreground and background value."""
    from perfception.radiance.render.background import grid_rays_to_unit
    from perfception.radiance.render.reference import reference_loss, render_rays_reference
    from perfception.radiance.train.background_step import BackgroundStep
    from perfception.radiance.train.step import TrainStep, composite_step
    from tests.radiance.helpers import as_double, random_grid
    from tests.radiance.helpers import random_rays as grid_rays

    grid = random_grid(r=8, fill=0.3, seed=31, density_range=(-50.0, 60.0))
    rays, _ = grid_rays(grid, n=40, seed=32, dtype=torch.float64)
    bg = random_background(seed=33, layers=3, height=4, density_scale=800.0)
    target = torch.rand(40, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(34))

    d = grid.density.double().requires_grad_(True)
    s = grid.sh.double().requires_grad_(True)
    c = bg.color.clone().requires_grad_(True)
    sig = bg.density.clone().requires_grad_(True)
    b_rgb, _ = render_background_reference(bg, grid_rays_to_unit(rays.origins, 8), rays.dirs, c, sig)
    ref = render_rays_reference(grid, rays, b_rgb, d, s)
    assert 0.2 < float((ref.transmittance > 0.05).double().mean()) < 0.95  # the background shows on part of the rays
    reference_loss(ref, target, sparsity, beta).backward()

    step = composite_step(
        TrainStep(backend),
        BackgroundStep(backend),
        as_double(grid),
        bg,
        rays,
        target,
        lambda_sparsity=sparsity,
        lambda_beta=beta,
    )
    assert step.mse == pytest.approx(float(torch.mean((ref.rgb.detach() - target) ** 2)), rel=1e-9)
    for got, want in (
        (step.foreground.grad_density, d.grad),
        (step.foreground.grad_sh, s.grad),
        (step.grad_color, c.grad),
        (step.grad_density, sig.grad),
    ):
        assert float(want.abs().max()) > 0
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-9 * float(want.abs().max()))


def test_background_tv_gradient_is_the_gradient_of_its_loss():
    from perfception.radiance.train.background_step import add_background_tv_, background_tv

    bg = random_background(seed=8, layers=3, height=4)
    gen = torch.Generator().manual_seed(3)
    gc, gd = torch.zeros_like(bg.color), torch.zeros_like(bg.density)
    add_background_tv_(bg, gc, gd, 1e-3, 2e-3, 0.3, gen)
    idx = torch.randint(0, bg.num_texels, (round(0.3 * bg.num_texels),), generator=torch.Generator().manual_seed(3))
    c = bg.color.clone().requires_grad_(True)
    s = bg.density.clone().requires_grad_(True)
    background_tv(bg, idx, 1e-3, 2e-3, c, s).backward()
    torch.testing.assert_close(gc, c.grad)
    torch.testing.assert_close(gd, s.grad)
    # the wrap in longitude: the last column's neighbour is the first
    last_col = torch.zeros_like(bg.density, dtype=torch.bool)
    last_col[..., -1] = True
    assert bool((gd[..., 0] != 0).any())


@pytest.mark.kernel
def test_the_kernels_background_step_is_the_pytorch_one():
    """Three whole steps (render, backward, TV, RMSProp) of the kernel's
    sparse background step against the dense PyTorch one, on an MSI with
    dropped texels: same parameters and RMSProp state; on 1 and 2 threads
    the kernel gives the same bits; its gradients and marks are left
    zeroed, and dropped texels never move."""
    from perfception.radiance.render.backend import Backend
    from perfception.radiance.train.optim import RMSProp

    def dropped():
        return random_background(seed=12, layers=3, height=6).drop_below(50.0)

    def three_steps(backend, threads):
        old_threads = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            bg = dropped()
            g = torch.Generator().manual_seed(13)
            tv_gen = torch.Generator().manual_seed(14)
            opt_c, opt_d = RMSProp(bg.color.reshape(-1, 3)), RMSProp(bg.density.reshape(-1))
            step = Backend.of(backend).ops.BackgroundStep()  # the seam's own object: its buffers are checked below
            for _ in range(3):
                o, d = random_rays(64, seed=int(torch.randint(0, 1000, (1,), generator=g)))
                out = step.render(bg, o, d)
                step.backward(torch.randn(out.rgb.shape, generator=g, dtype=out.rgb.dtype) * (out.rgb - 0.3))
                step.add_tv(bg, 1e-3, 2e-3, 0.2, tv_gen)
                step.update(bg, opt_c, opt_d, lr_color=0.1, lr_density=3.0)
        finally:
            torch.set_num_threads(old_threads)
        return (bg.color, bg.density, opt_c.avg_sq, opt_d.avg_sq), step

    want, _ = three_steps("torch", 1)
    one, _ = three_steps("kernel", 1)
    two, step = three_steps("kernel", 2)
    for a, b, c in zip(want, one, two):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-12)
        assert torch.equal(b, c)
    buffers = step._buffers
    assert not bool(buffers.grad_color.any() or buffers.grad_density.any() or buffers.marks.any())
    start = dropped()
    moved = two[1] != start.density
    assert bool(moved[start.active].any()) and not bool(moved[~start.active].any())
    assert bool((two[3] != 0).any())
