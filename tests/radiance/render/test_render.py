"""Both fast renderers against the per-ray float64 reference, values and gradients."""

import dataclasses

import numpy as np
import pytest
import torch

from perfception.geometry.normalization import Normalization
from perfception.radiance import _kernel as plenoxel_kernel
from perfception.radiance._kernel import load_kernel
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
from perfception.radiance.render.backend import render
from perfception.radiance.render.rays import RayBatch, to_grid_space
from perfception.radiance.render.reference import reference_loss, render_rays_reference
from perfception.radiance.render.torch_renderer import render_rays
from perfception.radiance.train.step import TrainStep
from tests.radiance.helpers import as_double, kernel_render, random_grid, random_rays


def test_forward_matches_the_reference(backend):
    grid = random_grid()
    rays, bg = random_rays(grid)
    ref_out = render_rays_reference(grid, rays, bg)
    ref, ref_t = ref_out.rgb, ref_out.transmittance
    out = render(grid, rays, bg, backend)
    torch.testing.assert_close(out.rgb.double(), ref, rtol=0, atol=2e-6)
    stopped = ref_t < 1e-7
    torch.testing.assert_close(out.transmittance.double()[~stopped], ref_t[~stopped], rtol=1e-5, atol=1e-7)
    assert out.samples_used < out.samples_in_box  # empty cells were skipped


def reference_grads(grid, rays, bg, cot):
    d = grid.density.double().requires_grad_(True)
    s = grid.sh.double().requires_grad_(True)
    rgb = render_rays_reference(grid, rays, bg.double(), d, s).rgb
    (rgb * cot).sum().backward()
    return d.grad, s.grad


def test_gradients_match_the_reference(backend):
    grid = random_grid(seed=3)
    rays, bg = random_rays(grid, seed=4, dtype=torch.float64)
    cot = torch.randn(len(bg), 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    gd_ref, gs_ref = reference_grads(grid, rays, bg, cot)
    g64 = as_double(grid)
    d = grid.density.double().requires_grad_(True)
    s = grid.sh.double().requires_grad_(True)
    if backend == "kernel":
        rgb = kernel_render(d, s, g64, rays, bg)
    else:
        rgb = render_rays(g64, rays, bg, d, s).rgb
    (rgb * cot).sum().backward()
    scale = gd_ref.abs().max()
    torch.testing.assert_close(d.grad, gd_ref, rtol=0, atol=1e-5 * scale)
    torch.testing.assert_close(s.grad, gs_ref, rtol=0, atol=1e-5 * gs_ref.abs().max())


@pytest.mark.slow
@pytest.mark.kernel
def test_gradcheck_kernel_and_torch_paths():
    # Tolerances tight enough that a 1 % error in the density gradient fails.
    grid = as_double(random_grid(r=4, fill=0.6, seed=7, density_range=(0.5, 30.0)))
    rays, bg = random_rays(grid, n=8, seed=8, dtype=torch.float64)
    inputs = (grid.density.clone().requires_grad_(True), grid.sh.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(
        lambda a, b: kernel_render(a, b, grid, rays, bg), inputs, eps=1e-6, atol=1e-8, rtol=1e-4
    )
    assert torch.autograd.gradcheck(
        lambda a, b: render_rays(grid, rays, bg, a, b).rgb, inputs, eps=1e-6, atol=1e-8, rtol=1e-4
    )


@pytest.mark.kernel
@pytest.mark.parametrize("sparsity,beta", [(0.0, 0.0), (1e-2, 0.0), (0.0, 1e-1)])
def test_training_step_gradients_agree(sparsity, beta):
    grid = random_grid(r=10, fill=0.3, seed=9, density_range=(0.0, 20.0))
    rays, bg = random_rays(grid, n=64, seed=10)
    target = torch.rand(64, 3, generator=torch.Generator().manual_seed(11))
    k = TrainStep("kernel")(grid, rays, target, bg, sparsity, beta)
    t = TrainStep("torch")(grid, rays, target, bg, sparsity, beta)
    assert k.mse == pytest.approx(t.mse, rel=1e-5)
    torch.testing.assert_close(k.grad_density, t.grad_density, rtol=1e-3, atol=1e-6 * t.grad_density.abs().max())
    torch.testing.assert_close(k.grad_sh, t.grad_sh, rtol=1e-3, atol=1e-6 * t.grad_sh.abs().max())


@pytest.mark.parametrize("sparsity,beta", [(0.0, 0.0), (1e-4, 0.0), (0.0, 1e-1), (1e-4, 1e-1)])
def test_training_loss_gradients_match_the_reference_up_to_opaque_densities(backend, sparsity, beta):
    # Densities up to 1e4 (optical depth up to 1,250 per sample at R = 8):
    # most rays stop part way, where T = exp(-depth) underflows.
    grid = random_grid(r=8, fill=0.35, seed=21, density_range=(-100.0, 1e4))
    rays, bg = random_rays(grid, n=48, seed=22, dtype=torch.float64)
    target = torch.rand(48, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(23))
    d = grid.density.double().requires_grad_(True)
    s = grid.sh.double().requires_grad_(True)
    ref_out = render_rays_reference(grid, rays, bg, d, s)
    assert 5 <= int((ref_out.transmittance < 1e-7).sum()) <= 43  # stopped and see-through rays both
    reference_loss(ref_out, target, sparsity, beta).backward()
    res = TrainStep(backend)(as_double(grid), rays, target, bg, sparsity, beta)
    assert res.mse == pytest.approx(float(torch.mean((ref_out.rgb.detach() - target) ** 2)), rel=1e-9)
    for got, want in ((res.grad_density, d.grad), (res.grad_sh, s.grad)):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-9 * float(want.abs().max()))


def test_float32_step_stays_finite_on_opaque_rays(backend):
    # The co3d preset's beta loss on rays whose T underflows in float32.
    grid = random_grid(r=8, fill=0.6, seed=24, density_range=(2000.0, 1e4))
    rays, bg = random_rays(grid, n=64, seed=25)
    target = torch.rand(64, 3, generator=torch.Generator().manual_seed(26))
    res = TrainStep(backend)(grid, rays, target, bg, 1e-10, 1e-5)
    assert torch.isfinite(res.grad_density).all() and torch.isfinite(res.grad_sh).all()
    assert bool(res.grad_density.abs().gt(0).any())


def test_rays_that_miss_see_the_background_and_opaque_rays_stop():
    r = 8
    idx = torch.arange(r)
    coords = torch.stack(torch.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    grid = PlenoxelGrid.from_coords(r, coords.numpy(), Normalization(np.zeros(3), 1.0), density=1000.0)
    grid.sh[:, 0] = (0.8 - 0.5) / 0.28209479177387814  # red channel 0.8 everywhere
    o = torch.tensor([[0.0, 0.0, -3.0], [5.0, 5.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    rays = to_grid_space(RayBatch(o, d), grid.world_to_grid, r)
    bg = torch.tensor([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3]])
    for backend in ("torch",) + (("kernel",) if load_kernel() else ()):
        out = render(grid, rays, bg, backend)
        torch.testing.assert_close(out.rgb[1], bg[1])
        assert out.transmittance[1] == 1.0
        torch.testing.assert_close(out.rgb[0], torch.tensor([0.8, 0.5, 0.5]), atol=1e-4, rtol=0)
        assert out.transmittance[0] < 1e-6


@pytest.mark.kernel
def test_empty_space_skipping_does_not_change_results():
    # A big grid with two small occupied blobs far apart: long empty runs to skip.
    r = 48
    g = torch.Generator().manual_seed(12)
    blob = torch.stack(torch.meshgrid(*(torch.arange(4),) * 3, indexing="ij"), -1).reshape(-1, 3)
    coords = torch.cat([blob + 5, blob + 38]).numpy()
    grid = PlenoxelGrid.from_coords(r, coords, Normalization(np.zeros(3), 1.0))
    grid = grid.with_data(
        torch.rand(grid.num_voxels, generator=g) * 20, torch.randn(grid.num_voxels, 27, generator=g) * 0.3
    )
    gw = grid.normalization.grid_to_world(r)
    target = torch.tensor([41.5, 41.5, 41.5]) @ torch.tensor(gw[:3, :3].T, dtype=torch.float32) + torch.tensor(
        gw[:3, 3], dtype=torch.float32
    )
    start = torch.tensor([6.5, 6.5, 6.5]) @ torch.tensor(gw[:3, :3].T, dtype=torch.float32) + torch.tensor(
        gw[:3, 3], dtype=torch.float32
    )
    o = (start - (target - start) * 0.5).repeat(30, 1) + torch.randn(30, 3, generator=g) * 0.02
    d = (target - o) / (target - o).norm(dim=1, keepdim=True)
    rays = to_grid_space(RayBatch(o, d), grid.world_to_grid, r)
    bg = torch.zeros(30, 3)
    a = render(grid, rays, bg, "kernel")
    b = render(grid, rays, bg, "torch")
    ref = render_rays_reference(grid, rays, bg).rgb
    torch.testing.assert_close(a.rgb.double(), ref, atol=2e-6, rtol=0)
    torch.testing.assert_close(b.rgb.double(), ref, atol=2e-6, rtol=0)
    assert a.samples_used == b.samples_used and a.samples_used < 0.2 * a.samples_in_box


@pytest.mark.kernel
def test_reused_training_step_buffers_stay_exact():
    grid = random_grid(r=10, fill=0.3, seed=13, density_range=(0.0, 20.0))
    step = TrainStep("kernel")
    for seed in (14, 15, 16):
        rays, bg = random_rays(grid, n=32, seed=seed)
        target = torch.rand(32, 3, generator=torch.Generator().manual_seed(seed))
        again = step(grid, rays, target, bg)
        fresh = TrainStep("kernel")(grid, rays, target, bg)
        torch.testing.assert_close(again.grad_density, fresh.grad_density, rtol=0, atol=0)
        torch.testing.assert_close(again.grad_sh, fresh.grad_sh, rtol=0, atol=0)
        touched = torch.zeros(grid.num_voxels, dtype=torch.bool)
        touched[again.rows] = True
        assert len(again.rows) == int(touched.sum())  # each row once
        assert not bool(again.grad_density[~touched].any())
        step.dirty(again.rows[:5])  # a caller adding to a few rows
        again.grad_density[again.rows[:5]] += 1.0


@pytest.mark.kernel
@pytest.mark.parametrize("threads", [2, 5])
def test_the_step_sums_every_threads_rows_like_one_thread(threads):
    # Thread 0 adds into the outputs, the others into compact buffers of their
    # touched rows: the sums must equal one thread's, and the per-thread row
    # slots must be left at -1 for the next step.
    grid = random_grid(r=12, fill=0.4, seed=21, density_range=(0.0, 30.0))
    old = torch.get_num_threads()
    try:
        results = {}
        for n in (1, threads):
            torch.set_num_threads(n)
            step = plenoxel_kernel.TrainStep()
            for seed in (22, 23):  # the second step reuses the buffers
                rays, bg = random_rays(grid, n=200, seed=seed)
                target = torch.rand(200, 3, generator=torch.Generator().manual_seed(seed))
                out = step(grid, rays, target, bg)
            assert bool((step._buffers.slots == -1).all()) and not bool(step._buffers.marks.any())
            results[n] = (out.grad_density.clone(), out.grad_sh.clone(), torch.sort(out.rows).values)
    finally:
        torch.set_num_threads(old)
    (d1, s1, r1), (dn, sn, rn) = results[1], results[threads]
    assert torch.equal(r1, rn) and len(r1) > 100
    torch.testing.assert_close(dn, d1, rtol=1e-5, atol=1e-6 * float(d1.abs().max()))
    torch.testing.assert_close(sn, s1, rtol=1e-5, atol=1e-6 * float(s1.abs().max()))


@pytest.mark.kernel
def test_kernel_entry_points_check_shapes_dtypes_and_rows():
    from perfception.radiance._kernel import grid_tensors, kernel_options, ray_tensors

    mod = load_kernel()
    grid = random_grid(r=6, fill=0.5, seed=40)
    rays, bg = random_rays(grid, n=8, seed=41)
    o, d, b = ray_tensors(rays, bg, torch.float32)
    op = kernel_options(mod, grid)
    cube = torch.empty(0)

    def render(o, d, b, t, op, box=(cube, cube)):  # a cube grid's rays pass no per-ray terms
        return mod.render(o, d, b, *box, t, op)

    render(o, d, b, grid_tensors(mod, grid), op)  # well formed
    cases = {
        "origins must be": lambda: render(o[:, :2].contiguous(), d, b, grid_tensors(mod, grid), op),
        "background must be": lambda: render(o, d, b[:4].contiguous(), grid_tensors(mod, grid), op),
        "dtype": lambda: render(o.double(), d, b, grid_tensors(mod, grid), op),
        "sh must be": lambda: render(o, d, b, grid_tensors(mod, grid, sh=grid.sh[:, :9].contiguous()), op),
        "cells must be": lambda: render(
            o, d, b, _set(grid_tensors(mod, grid), cells=torch.zeros(2, 2, 2, dtype=torch.uint8)), op
        ),
        "blocks must be": lambda: render(
            o, d, b, _set(grid_tensors(mod, grid), blocks=torch.zeros(3, 3, 3, dtype=torch.uint8)), op
        ),
        "given together": lambda: render(o, d, b, grid_tensors(mod, grid), op, (d, cube)),
        "view_dirs must be": lambda: render(o, d, b, grid_tensors(mod, grid), op, (d[:4].contiguous(), torch.ones(4))),
        "step_scale must be": lambda: render(o, d, b, grid_tensors(mod, grid), op, (d, torch.ones(8).double())),
        "links must be": lambda: render(o, d, b, _set(grid_tensors(mod, grid), links=grid.links.long()), op),
    }
    for message, call in cases.items():
        with pytest.raises(RuntimeError, match=message):
            call()
    # links that point past the data arrays: refused where they are read, not read.
    short = grid_tensors(mod, grid, density=grid.density[:5].contiguous(), sh=grid.sh[:5].contiguous())
    with pytest.raises(RuntimeError, match="links hold rows outside"):
        render(o, d, b, short, op)
    step = plenoxel_kernel.TrainStep()
    step(grid, rays, torch.rand(8, 3), bg)
    step._buffers.dirty_rows = torch.tensor([grid.num_voxels + 3])
    with pytest.raises(RuntimeError, match=r"dirty_rows must lie in \[0, N\)"):
        step(grid, rays, torch.rand(8, 3), bg)
    with pytest.raises(RuntimeError, match="target must be"):
        TrainStep("kernel")(grid, rays, torch.rand(7, 3), bg)


def _set(t, **fields):
    for k, v in fields.items():
        setattr(t, k, v)
    return t


def test_the_near_clip_is_the_same_in_every_renderer(backend):
    """Rays from inside the grid: with a near clip the samples start at that
    share of the origin's distance to the centre, in both fast paths as in
    the reference (values and gradients), and the result differs without it."""
    grid = random_grid(r=8, fill=0.5, seed=41, density_range=(-5.0, 30.0))
    g = torch.Generator().manual_seed(42)
    o = (torch.rand(24, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2  # inside [-1, 1]^3
    d = torch.randn(24, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    rays = to_grid_space(RayBatch(o, d), grid.world_to_grid, 8, near_clip=0.5)
    assert rays.near_clip == 0.5 and bool((rays.tmin > 0).all())
    bg = torch.rand(24, 3, generator=g, dtype=torch.float64)
    target = torch.rand(24, 3, generator=g, dtype=torch.float64)
    dd = grid.density.double().requires_grad_(True)
    ref = render_rays_reference(grid, rays, bg, dd, grid.sh.double())
    reference_loss(ref, target).backward()
    res = TrainStep(backend)(as_double(grid), rays, target, bg)
    torch.testing.assert_close(res.rgb, ref.rgb.detach(), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(res.grad_density, dd.grad, rtol=1e-6, atol=1e-9 * float(dd.grad.abs().max()))
    out = render(as_double(grid), rays, bg, backend)
    torch.testing.assert_close(out.rgb, ref.rgb.detach(), rtol=1e-9, atol=1e-9)
    unclipped = render(as_double(grid), to_grid_space(RayBatch(o, d), grid.world_to_grid, 8), bg, backend)
    assert float((unclipped.rgb - out.rgb).abs().max()) > 0.05


def test_a_turned_cube_renders_the_same_world(backend):
    """The same voxels stored in a cube turned 90 degrees about z (object
    cubes are turned to the cameras' up) render the same image: rays are
    turned into the cube's frame with their origins."""
    from perfception.radiance.evaluate.metrics import render_camera

    r = 8
    a = random_grid(r=r, fill=0.4, seed=51, density_range=(-5.0, 40.0))
    sh = torch.zeros_like(a.sh)
    sh[:, 0::9] = torch.randn(a.num_voxels, 3, generator=torch.Generator().manual_seed(52))  # view-independent colour
    a = a.with_data(a.density, sh)
    i, j, k = a.coords.unbind(1)
    turned_coords = torch.stack([r - 1 - j, i, k], 1)  # unit' = Rz(90) unit
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    b = PlenoxelGrid.from_coords(
        r, turned_coords.numpy(), Normalization(np.zeros(3), 1.0, rot), dens=a.density, sh=a.sh
    )
    from perfception.geometry.camera import Camera
    from perfception.geometry.conventions import look_at

    cam = Camera(40, 30, 35.0, 35.0, 19.5, 14.5, look_at(np.array([2.2, -1.4, 1.1]), np.zeros(3)))
    img_a = render_camera(a, cam, "white", backend).rgb
    img_b = render_camera(dataclasses.replace(b, _cache={}), cam, "white", backend).rgb
    assert img_a.std() > 0.05
    np.testing.assert_allclose(img_b, img_a, atol=2e-5)


def test_a_box_grid_renders_as_the_reference_and_trains_on_the_pytorch_path(backend):
    """A box (svox2's per-axis radius): each ray steps its own length per
    voxel and reads the SH at its view direction, in every renderer; the
    PyTorch path's gradients are the reference's, and the kernel, which
    trains cubes only, says so."""
    from perfception.radiance.render.backend import Backend

    a = random_grid(seed=61)
    norm = Normalization.box(np.zeros(3), [1.0, 0.45, 0.8])
    box = PlenoxelGrid.from_coords(a.resolution, a.coords.numpy(), norm, dens=a.density, sh=a.sh)
    rays, bg = random_rays(box, seed=62, dtype=torch.float64)
    assert rays.step_scale is not None and float(rays.step_scale.max() - rays.step_scale.min()) > 0.05
    ref = render_rays_reference(box, rays, bg)
    out = render(as_double(box), rays, bg, backend)
    torch.testing.assert_close(out.rgb, ref.rgb, rtol=0, atol=1e-9)
    as_cube = render_rays_reference(box, dataclasses.replace(rays, view_dirs=None, step_scale=None), bg)
    assert float((as_cube.rgb - ref.rgb).abs().max()) > 0.05  # the per-ray terms matter here
    target = torch.rand(len(bg), 3, dtype=torch.float64, generator=torch.Generator().manual_seed(63))
    if backend == "kernel":
        with pytest.raises(ValueError, match="trains cube grids only"):
            Backend.of("kernel").ops.TrainStep()(as_double(box), rays, target, bg)
        return
    cot = torch.randn(len(bg), 3, dtype=torch.float64, generator=torch.Generator().manual_seed(64))
    gd_ref, gs_ref = reference_grads(box, rays, bg, cot)
    d = box.density.double().requires_grad_(True)
    s = box.sh.double().requires_grad_(True)
    (render_rays(as_double(box), rays, bg, d, s).rgb * cot).sum().backward()
    torch.testing.assert_close(d.grad, gd_ref, rtol=0, atol=1e-9 * gd_ref.abs().max())
    torch.testing.assert_close(s.grad, gs_ref, rtol=0, atol=1e-9 * gs_ref.abs().max())
