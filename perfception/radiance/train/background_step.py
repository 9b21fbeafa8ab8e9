"""The background model's training step: its gradients, its TV and its
RMSProp, on the fused kernel (CPU) or by PyTorch (CPU or CUDA).

:class:`BackgroundStep` renders the background of a batch of rays, takes
``dL/dB`` back into the multi-sphere image (:mod:`.background`), adds
svox2's TV on a random share of the texels and steps RMSProp on the texels
the step touched, as svox2 trains its background.

On the kernel the MSI-sized gradients are kept between steps and are zero
except on the texels a step wrote, which the kernel marks as it writes them
(a byte per texel); RMSProp walks the marked texels in ascending order and
clears them. Nothing the size of the MSI is allocated, zeroed or scanned in
a step but its marks. On the fox's
16 x 512 x 1024 MSI (8.4M texels, 134 MB of float32 gradients) the dense
step took 226 ms of a 5,000-ray batch on 2 cores (61 ms zeroing fresh
gradients, 49 ms of TV by tensor ops, 25 ms scanning for touched texels),
more than the foreground's whole step. The PyTorch path keeps the dense
form: autograd, tensor ops and a masked update.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._kernel import kernel_for
from ..render.background import (
    Background,
    BackgroundOutput,
    background_kernel_options,
    background_kernel_tensors,
    render_background,
)
from .optim import RMSProp


@dataclass
class _KernelBuffers:
    """Gradients (L, H, W, 3) and (L, H, W), zero except where ``marks``
    (L, H, W) uint8 is 1."""

    grad_color: torch.Tensor
    grad_density: torch.Tensor
    marks: torch.Tensor

    @staticmethod
    def zeros(bg: Background) -> _KernelBuffers:
        return _KernelBuffers(
            torch.zeros_like(bg.color), torch.zeros_like(bg.density), torch.zeros(bg.density.shape, dtype=torch.uint8)
        )

    def fits(self, bg: Background) -> bool:
        return self.grad_color.shape == bg.color.shape and self.grad_color.dtype == bg.color.dtype


class BackgroundStep:
    """One training step of the background model, in three calls:
    :meth:`render` then :meth:`backward` (the loss's gradient), optionally
    :meth:`add_tv`, then :meth:`update` (RMSProp, which ends the step).

    Between :meth:`backward` and :meth:`update`, ``grad_color`` (L, H, W, 3)
    and ``grad_density`` (L, H, W) hold the step's gradients w.r.t. the raw
    colour coefficients and density (on the kernel: buffers kept between
    steps, valid until :meth:`update` clears them).

    ``backend``: ``kernel``, ``torch`` or ``auto`` (:func:`.kernel.kernel_for`).
    """

    def __init__(self, backend: str = "auto"):
        self.backend = backend
        self.grad_color: torch.Tensor | None = None
        self.grad_density: torch.Tensor | None = None
        self._buffers: _KernelBuffers | None = None
        self._cache = None
        self._pending = None

    def _mod(self, bg: Background):
        return kernel_for(self.backend, bg.density.device)

    def render(self, bg: Background, origins: torch.Tensor, dirs: torch.Tensor) -> BackgroundOutput:
        """The background (detached) of (B, 3) unit-cube rays (origins in the
        grid's unit-cube frame, unit directions)."""
        mod = self._mod(bg)
        if mod is None:
            color = bg.color.detach().requires_grad_(True)
            density = bg.density.detach().requires_grad_(True)
            out = render_background(bg, origins, dirs, color, density, backend="torch")
            self._pending = ("torch", out.rgb, color, density)
            return BackgroundOutput(out.rgb.detach(), out.log_transmittance.detach())
        o, d = origins.to(bg.density.dtype).contiguous(), dirs.to(bg.density.dtype).contiguous()
        if self._cache is None:
            self._cache = mod.BackgroundCache()
        t = background_kernel_tensors(mod, bg, bg.color, bg.density)
        rgb, log_t = mod.background_forward_train(o, d, t, self._cache, background_kernel_options(mod))
        self._pending = ("kernel", bg, t)
        return BackgroundOutput(rgb, log_t)

    def backward(self, grad_rgb: torch.Tensor) -> None:
        """Take ``dL/dB`` (B, 3) of the last :meth:`render` into the gradients."""
        if self._pending is None:
            raise RuntimeError("BackgroundStep.backward needs a render first")
        (path, *pending), self._pending = self._pending, None
        if path == "torch":
            rgb, color, density = pending
            rgb.backward(grad_rgb.to(rgb.dtype))
            self.grad_color, self.grad_density = color.grad, density.grad
            return
        bg, t = pending
        mod = self._mod(bg)
        b = self._kernel_buffers(bg)
        dtype = bg.density.dtype
        mod.background_backward_cached(
            self._cache,
            t,
            grad_rgb.to(dtype).contiguous(),
            torch.zeros(len(grad_rgb), dtype=dtype),
            b.grad_color,
            b.grad_density,
            b.marks,
            background_kernel_options(mod),
        )

    def add_tv(
        self,
        bg: Background,
        lambda_color: float,
        lambda_density: float,
        fraction: float,
        generator: torch.Generator,
    ) -> None:
        """Add the gradient of svox2's TV on a random ``fraction`` of the
        texels (:func:`add_background_tv_`, the same draw from ``generator``)."""
        if lambda_color <= 0 and lambda_density <= 0:
            return
        mod = self._mod(bg)
        if mod is None:
            add_background_tv_(
                bg, self.grad_color, self.grad_density, lambda_color, lambda_density, fraction, generator
            )
            return
        b = self._kernel_buffers(bg)
        # ascending, so the texels' reads and writes are prefetched (the sum
        # is the same; only its order changes)
        idx = torch.sort(tv_texels(bg, fraction, generator)).values
        t = background_kernel_tensors(mod, bg, bg.color, bg.density)
        mod.background_tv(idx, t, b.grad_color, b.grad_density, lambda_color, lambda_density, b.marks)

    def update(
        self,
        bg: Background,
        opt_color: RMSProp,
        opt_density: RMSProp,
        *,
        lr_color: float,
        lr_density: float,
    ) -> None:
        """One RMSProp step of both groups on the texels the step touched
        (active, with a non-zero gradient), as svox2 updates; ends the step."""
        mod = self._mod(bg)
        if mod is None:
            background_rmsprop_step(
                bg, self.grad_color, self.grad_density, opt_color, opt_density, lr_color=lr_color, lr_density=lr_density
            )
        else:
            b = self._kernel_buffers(bg)
            mod.background_rmsprop_marked(
                bg.density,
                b.grad_density,
                opt_density.avg_sq,
                bg.color,
                b.grad_color,
                opt_color.avg_sq,
                bg.active.contiguous().view(torch.uint8),
                b.marks,
                lr_density,
                lr_color,
                opt_density.beta,
                opt_density.eps,
                torch.get_num_threads(),
            )
        self.grad_color = self.grad_density = None

    def _kernel_buffers(self, bg: Background) -> _KernelBuffers:
        if self._buffers is None or not self._buffers.fits(bg):
            self._buffers = _KernelBuffers.zeros(bg)
        b = self._buffers
        self.grad_color, self.grad_density = b.grad_color, b.grad_density
        return b


def tv_texels(bg: Background, fraction: float, generator: torch.Generator) -> torch.Tensor:
    """The texels (int64, with repeats) whose TV enters a step: a uniform
    draw of ``round(fraction * texels)`` (at least 1) from ``generator``."""
    m = max(1, int(round(fraction * bg.num_texels)))
    return torch.randint(0, bg.num_texels, (m,), generator=generator)


def _tv_neighbours(bg: Background, idx: torch.Tensor) -> tuple:
    """Each texel's next column (wrapping in longitude), row and layer (clamped)."""
    n_layers, h, w = bg.nlayers, bg.height, bg.width
    z, rem = idx // (h * w), idx % (h * w)
    y, x = rem // w, rem % w
    nx = (z * h + y) * w + (x + 1) % w
    ny = (z * h + torch.clamp(y + 1, max=h - 1)) * w + x
    nz = (torch.clamp(z + 1, max=n_layers - 1) * h + y) * w + x
    return nx, ny, nz


def add_background_tv_(
    bg: Background,
    grad_color: torch.Tensor,
    grad_density: torch.Tensor,
    lambda_color: float,
    lambda_density: float,
    fraction: float,
    generator: torch.Generator,
) -> None:
    """Add the gradient of svox2's total variation on a random ``fraction`` of
    the texels (:func:`tv_texels`) to ``grad_color`` (L, H, W, 3) and
    ``grad_density`` (L, H, W): per channel ``sqrt(dx^2 + dy^2 + dz^2)``
    with forward differences to the next column (wrapping in longitude), the
    next row (none after the last) and the next layer (none after the
    last), averaged over the drawn texels and weighted by ``lambda_color`` /
    ``lambda_density``. By tensor ops (CPU or CUDA)."""
    idx = tv_texels(bg, fraction, generator).to(bg.density.device)
    m = len(idx)
    nx, ny, nz = _tv_neighbours(bg, idx)
    for data, grad, lam in (
        (bg.color.reshape(-1, 3), grad_color.reshape(-1, 3), lambda_color),
        (bg.density.reshape(-1, 1), grad_density.reshape(-1, 1), lambda_density),
    ):
        if lam <= 0:
            continue
        v = data[idx]
        dx, dy, dz = data[nx] - v, data[ny] - v, data[nz] - v
        norm = torch.sqrt(dx * dx + dy * dy + dz * dz + 1e-9)
        scale = lam / m
        grad.index_add_(0, idx, -(dx + dy + dz) / norm * scale)
        grad.index_add_(0, nx, dx / norm * scale)
        grad.index_add_(0, ny, dy / norm * scale)
        grad.index_add_(0, nz, dz / norm * scale)


def background_tv(
    bg: Background, idx: torch.Tensor, lambda_color: float, lambda_density: float, color=None, density=None
):
    """The TV loss of :func:`add_background_tv_` on given texel indices, by
    plain tensor ops (differentiable; for tests)."""
    color = bg.color if color is None else color
    density = bg.density if density is None else density
    nx, ny, nz = _tv_neighbours(bg, idx)
    loss = 0.0
    for data, lam in ((color.reshape(-1, 3), lambda_color), (density.reshape(-1, 1), lambda_density)):
        v = data[idx]
        dx, dy, dz = data[nx] - v, data[ny] - v, data[nz] - v
        loss = loss + lam * torch.sqrt(dx * dx + dy * dy + dz * dz + 1e-9).sum() / len(idx)
    return loss


def background_rmsprop_step(
    bg: Background,
    grad_color: torch.Tensor,
    grad_density: torch.Tensor,
    opt_color: RMSProp,
    opt_density: RMSProp,
    *,
    lr_color: float,
    lr_density: float,
) -> None:
    """One RMSProp step of both background groups on the texels with a
    non-zero gradient that are active, as svox2 updates; dense gradients, by
    tensor ops (CPU or CUDA)."""
    touched = bg.active.reshape(-1) & ((grad_color.reshape(-1, 3) != 0).any(1) | (grad_density.reshape(-1) != 0))
    opt_density.step(bg.density.reshape(-1), grad_density.reshape(-1), lr_density, touched)
    opt_color.step(bg.color.reshape(-1, 3), grad_color.reshape(-1, 3), lr_color, touched)
