"""The fused C++/OpenMP CPU Plenoxel kernel (``csrc/plenoxel_cpu.cpp``), built
on first use (see :mod:`perfception.extension` for the build and fallback),
and every call into it.

This module is one side of the backend seam; :mod:`._torch_impl` is the
other. Each op below has a twin there with the same signature and the same
outputs (``tests/radiance/test_backends.py`` runs every op on both and
compares them); :class:`~.render.backend.Backend` picks the module. State an
op keeps between calls (the training step's gradient buffers, the
background's marks) is owned by the op's object here, never by its caller.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..extension import CppKernel

CSRC = Path(__file__).with_name("csrc")
SOURCE = CSRC / "plenoxel_cpu.cpp"
#: the build of the kernel (its rule picks the backend: :class:`perfception.extension.Backend`)
KERNEL = CppKernel(
    "perfception_plenoxel_cpu",
    SOURCE,
    "fused CPU Plenoxel kernel",
    headers=tuple(sorted((CSRC / "plenoxel").glob("*.h"))),
)


def load_kernel(verbose: bool = False):
    """The compiled module, or None (with one warning) if it cannot be built.

    Set ``PERFCEPTION_NO_KERNEL=1`` to never try (the PyTorch path is used).
    """
    return KERNEL.load(verbose)


def _mod():
    """The compiled module, or the error saying why it cannot be built (the "kernel" backend's rule)."""
    return KERNEL.for_backend("kernel")


# --- the kernel's typed arguments -----------------------------------------------


def grid_tensors(mod, grid, density=None, sh=None):
    """The kernel's view of a grid (``GridTensors``), optionally with other values."""
    t = mod.GridTensors()
    t.links = grid.links.contiguous()
    t.density = (grid.density if density is None else density).contiguous()
    t.sh = (grid.sh if sh is None else sh).contiguous()
    t.cells = grid.cell_occupancy()
    t.blocks = grid.block_occupancy()
    return t


def kernel_options(mod, grid, lambda_sparsity: float = 0.0, lambda_beta: float = 0.0, near_clip: float = 0.0):
    """The kernel's scalar ``Options`` for a call on ``grid``."""
    from .grid.plenoxel_grid import BLOCK
    from .render.rays import SIGMA_THRESH, STEP, STOP_THRESH

    op = mod.Options()
    op.near_clip = float(near_clip)
    op.delta, op.step, op.sigma_thresh, op.stop_thresh = STEP * grid.delta, STEP, SIGMA_THRESH, STOP_THRESH
    op.block, op.threads = BLOCK, torch.get_num_threads()
    op.lambda_sparsity, op.lambda_beta = float(lambda_sparsity), float(lambda_beta)
    return op


def ray_tensors(rays, background: torch.Tensor, dtype, box: bool = False) -> tuple:
    """The rays' origins, directions and background as the kernel takes them
    (``box``: the caller passes a box grid's per-ray terms itself)."""
    if (rays.step_scale is not None or rays.view_dirs is not None) and not box:
        raise ValueError(
            "the fused kernel trains cube grids only: this grid is a box (svox2's per-axis radius); "
            "render it, or train it on the PyTorch path (backend 'torch')"
        )
    return rays.origins.to(dtype).contiguous(), rays.dirs.to(dtype).contiguous(), background.to(dtype).contiguous()


def background_tensors(mod, bg, color: torch.Tensor, density: torch.Tensor):
    """The kernel's view of a background model (``BackgroundTensors``) with these values."""
    from .render.background import BACKGROUND_DELTA

    t = mod.BackgroundTensors()
    t.color, t.density = color.detach().contiguous(), density.detach().contiguous()
    t.active = bg.active.contiguous().view(torch.uint8)
    t.brightness, t.delta = float(bg.brightness), float(BACKGROUND_DELTA)
    return t


def background_options(mod):
    """The kernel's ``Options`` for a background call (step, early stop, threads)."""
    from .render.rays import STEP, STOP_THRESH

    op = mod.Options()
    op.step, op.stop_thresh, op.threads = STEP, STOP_THRESH, torch.get_num_threads()
    return op


# --- forward rendering ------------------------------------------------------------


def render(grid, rays, background: torch.Tensor, chunk: int = 16384):
    """Forward rendering of grid-space rays (no gradients): a
    :class:`~.render.torch_renderer.RenderOutput`. ``chunk`` is unused (the
    kernel marches every ray in one call)."""
    from .render.torch_renderer import RenderOutput

    mod = _mod()
    dtype = grid.density.dtype
    none = torch.empty(0, dtype=dtype)
    box = [none, none]
    if rays.step_scale is not None or rays.view_dirs is not None:
        scale = torch.ones(len(rays)) if rays.step_scale is None else rays.step_scale
        box = [x.to(dtype).contiguous() for x in (rays.sh_dirs, scale)]
    rgb, log_t, depth, counts = mod.render(
        *ray_tensors(rays, background, dtype, box=True),
        *box,
        grid_tensors(mod, grid),
        kernel_options(mod, grid, near_clip=rays.near_clip),
    )
    return RenderOutput(rgb, torch.exp(log_t), depth, log_t, int(counts[0]), int(counts[1]))


class _BackgroundRender(torch.autograd.Function):
    """The background on the kernel: forward ``background_forward``,
    backward ``background_backward`` (which re-marches the rays)."""

    @staticmethod
    def forward(ctx, color, density, bg, origins, dirs):
        mod = _mod()
        o, d = origins.to(density.dtype).contiguous(), dirs.to(density.dtype).contiguous()
        rgb, log_t = mod.background_forward(o, d, background_tensors(mod, bg, color, density), background_options(mod))
        ctx.save_for_backward(color, density)
        ctx.bg, ctx.rays = bg, (o, d)
        return rgb, log_t

    @staticmethod
    def backward(ctx, grad_rgb, grad_log_t):
        mod = _mod()
        color, density = ctx.saved_tensors
        o, d = ctx.rays
        gc, gd = torch.zeros_like(color), torch.zeros_like(density)
        grad_rgb = torch.zeros_like(o) if grad_rgb is None else grad_rgb.contiguous()
        grad_log_t = torch.zeros(len(o), dtype=o.dtype) if grad_log_t is None else grad_log_t.contiguous()
        t = background_tensors(mod, ctx.bg, color, density)
        no_marks = torch.empty(0, dtype=torch.uint8)
        mod.background_backward(o, d, t, grad_rgb, grad_log_t, gc, gd, no_marks, background_options(mod))
        return gc, gd, None, None, None


def render_background(bg, origins: torch.Tensor, dirs: torch.Tensor, color: torch.Tensor, density: torch.Tensor):
    """(B, 3) unit-cube rays through the MSI, differentiable in ``color`` and
    ``density``: a :class:`~.render.background.BackgroundOutput`."""
    from .render.background import BackgroundOutput

    rgb, log_t = _BackgroundRender.apply(color, density, bg, origins, dirs)
    return BackgroundOutput(rgb, log_t)


# --- the training step --------------------------------------------------------------


@dataclass
class StepBuffers:
    """The fused step's outputs and scratch, kept between calls: gradients
    ``grad_density`` (N,) and ``grad_sh`` (N, 27), zero except on
    ``dirty_rows`` (cleared by the next call); per-thread row ``slots``
    (threads, N) int32, always left -1, and row ``marks`` (N,) uint8, always
    left zeroed. (Threads other than the first sum their gradients in
    compact buffers of the rows they touched, kept by the kernel.)"""

    grad_density: torch.Tensor
    grad_sh: torch.Tensor
    slots: torch.Tensor
    marks: torch.Tensor
    dirty_rows: torch.Tensor

    @staticmethod
    def zeros(n: int, dtype, threads: int) -> StepBuffers:
        return StepBuffers(
            torch.zeros(n, dtype=dtype),
            torch.zeros(n, 27, dtype=dtype),
            torch.full((threads, n), -1, dtype=torch.int32),
            torch.zeros(n, dtype=torch.uint8),
            torch.zeros(0, dtype=torch.int64),
        )

    def fits(self, n: int, dtype, threads: int) -> bool:
        return self.grad_density.shape[0] == n and self.grad_density.dtype == dtype and self.slots.shape[0] >= threads

    def for_kernel(self, mod):
        b = mod.StepBuffers()
        b.grad_density, b.grad_sh, b.slots, b.marks = self.grad_density, self.grad_sh, self.slots, self.marks
        b.dirty_rows = self.dirty_rows
        return b


class TrainStep:
    """The fused training step (forward + backward of MSE, sparsity and beta
    in one march). Its gradients are buffers kept between calls, zero
    except on the rows the last step wrote (cleared by the next call, with
    the rows :meth:`dirty` names)."""

    def __init__(self):
        self._buffers: StepBuffers | None = None

    def dirty(self, rows: torch.Tensor) -> None:
        """Rows of the returned gradients written after the step (TV): cleared next call."""
        from .train.step import union_rows

        if self._buffers is not None:
            b = self._buffers
            b.dirty_rows = union_rows(b.grad_density.shape[0], b.dirty_rows, rows.cpu()).contiguous()

    def __call__(self, grid, rays, targets, background, lambda_sparsity: float = 0.0, lambda_beta: float = 0.0):
        """A :class:`~.train.step.StepResult` (its gradients are this object's buffers)."""
        from .train.step import StepResult

        mod = _mod()
        op = kernel_options(mod, grid, lambda_sparsity, lambda_beta, rays.near_clip)
        dtype = grid.density.dtype
        if self._buffers is None or not self._buffers.fits(grid.num_voxels, dtype, op.threads):
            self._buffers = StepBuffers.zeros(grid.num_voxels, dtype, op.threads)
        b = self._buffers
        rgb, stats, rows, log_t = mod.forward_backward(
            *ray_tensors(rays, background, dtype),
            targets.to(dtype).contiguous(),
            mod.Target.COLOR,
            grid_tensors(mod, grid),
            b.for_kernel(mod),
            op,
        )
        b.dirty_rows = rows
        mse = float(stats[0]) / max(1, 3 * len(rgb))
        return StepResult(rgb, log_t, mse, b.grad_density, b.grad_sh, rows, int(stats[1]), int(stats[2]))


def color_gradients(grid, rays, background, grad_rgb, density=None, sh=None) -> tuple:
    """``(dL/d density (N,), dL/d SH (N, 27))`` for ``grad_rgb`` = dL/dC (B, 3)
    of the rays' colours (at ``density`` / ``sh`` in place of the grid's
    values): the step's backward with the loss's gradient given."""
    mod = _mod()
    density = grid.density if density is None else density
    sh = grid.sh if sh is None else sh
    op = kernel_options(mod, grid, near_clip=rays.near_clip)
    b = StepBuffers.zeros(len(density), density.dtype, op.threads)
    mod.forward_backward(
        *ray_tensors(rays, background, density.dtype),
        grad_rgb.to(density.dtype).contiguous(),
        mod.Target.GRAD_COLOR,
        grid_tensors(mod, grid, density, sh),
        b.for_kernel(mod),
        op,
    )
    return b.grad_density, b.grad_sh


def add_tv_grads_(grid, grad_density, grad_sh, *, weight_density, weight_sh, base_rows, norm=1.0) -> torch.Tensor:
    """Both groups' TV gradients in one loop (:func:`.train.losses.add_tv_grads_`)."""
    s = grid.resolution / 256.0 / norm
    return _mod().tv_grad(
        grid.links.contiguous(),
        grid.coords.contiguous(),
        base_rows.contiguous(),
        grid.density.contiguous(),
        grid.sh.contiguous(),
        grad_density,
        grad_sh,
        weight_density * s,
        weight_sh * s,
    )


def rmsprop_step_rows(rows, density, grad_density, opt_density, sh, grad_sh, opt_sh, *, lr_density, lr_sh) -> None:
    """Both groups' RMSProp on ``rows`` in one pass (:func:`.train.optim.rmsprop_step_rows`)."""
    if not (density.is_contiguous() and sh.is_contiguous()):
        raise ValueError("the fused RMSProp updates contiguous density and SH in place, not these views")
    _mod().rmsprop_rows(
        rows.contiguous(),
        density,
        grad_density.contiguous(),
        opt_density.avg_sq,
        sh,
        grad_sh.contiguous(),
        opt_sh.avg_sq,
        lr_density,
        lr_sh,
        opt_density.beta,
        opt_density.eps,
        torch.get_num_threads(),
    )


# --- the background model's training step --------------------------------------


@dataclass
class _BackgroundBuffers:
    """Gradients (L, H, W, 3) and (L, H, W), zero except where ``marks``
    (L, H, W) uint8 is 1."""

    grad_color: torch.Tensor
    grad_density: torch.Tensor
    marks: torch.Tensor

    @staticmethod
    def zeros(bg) -> _BackgroundBuffers:
        marks = torch.zeros(bg.density.shape, dtype=torch.uint8)
        return _BackgroundBuffers(torch.zeros_like(bg.color), torch.zeros_like(bg.density), marks)

    def fits(self, bg) -> bool:
        return self.grad_color.shape == bg.color.shape and self.grad_color.dtype == bg.color.dtype


class BackgroundStep:
    """The background model's step on the kernel (see
    :class:`.train.background_step.BackgroundStep`): gradients kept between
    steps, zero except on the texels a step marked; the forward's samples
    kept for the backward."""

    def __init__(self):
        self.grad_color: torch.Tensor | None = None
        self.grad_density: torch.Tensor | None = None
        self._buffers: _BackgroundBuffers | None = None
        self._cache = None
        self._pending = None

    def render(self, bg, origins: torch.Tensor, dirs: torch.Tensor):
        from .render.background import BackgroundOutput

        mod = _mod()
        o, d = origins.to(bg.density.dtype).contiguous(), dirs.to(bg.density.dtype).contiguous()
        if self._cache is None:
            self._cache = mod.BackgroundCache()
        t = background_tensors(mod, bg, bg.color, bg.density)
        rgb, log_t = mod.background_forward_train(o, d, t, self._cache, background_options(mod))
        self._pending = (bg, t)
        return BackgroundOutput(rgb, log_t)

    def backward(self, grad_rgb: torch.Tensor) -> None:
        if self._pending is None:
            raise RuntimeError("BackgroundStep.backward needs a render first")
        (bg, t), self._pending = self._pending, None
        mod, b, dtype = _mod(), self._buffers_for(bg), bg.density.dtype
        no_log_t = torch.zeros(len(grad_rgb), dtype=dtype)
        mod.background_backward_cached(
            self._cache,
            t,
            grad_rgb.to(dtype).contiguous(),
            no_log_t,
            b.grad_color,
            b.grad_density,
            b.marks,
            background_options(mod),
        )

    def add_tv(self, bg, lambda_color: float, lambda_density: float, fraction: float, generator) -> None:
        from .train.background_step import tv_texels

        mod, b = _mod(), self._buffers_for(bg)
        # ascending, so the texels' reads and writes are prefetched (the sum
        # is the same; only its order changes)
        idx = torch.sort(tv_texels(bg, fraction, generator)).values
        t = background_tensors(mod, bg, bg.color, bg.density)
        mod.background_tv(idx, t, b.grad_color, b.grad_density, lambda_color, lambda_density, b.marks)

    def update(self, bg, opt_color, opt_density, *, lr_color: float, lr_density: float) -> None:
        b = self._buffers_for(bg)
        active = bg.active.contiguous().view(torch.uint8)
        _mod().background_rmsprop_marked(
            bg.density,
            b.grad_density,
            opt_density.avg_sq,
            bg.color,
            b.grad_color,
            opt_color.avg_sq,
            active,
            b.marks,
            lr_density,
            lr_color,
            opt_density.beta,
            opt_density.eps,
            torch.get_num_threads(),
        )
        self.grad_color = self.grad_density = None

    def _buffers_for(self, bg) -> _BackgroundBuffers:
        if self._buffers is None or not self._buffers.fits(bg):
            self._buffers = _BackgroundBuffers.zeros(bg)
        b = self._buffers
        self.grad_color, self.grad_density = b.grad_color, b.grad_density
        return b
