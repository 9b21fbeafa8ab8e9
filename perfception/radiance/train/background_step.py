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
a step but its marks (a fox-sized MSI's dense gradients are 134 MB). The
PyTorch path keeps the dense form: autograd, tensor ops and a masked
update. Both are in the seam modules (:mod:`.._kernel`, :mod:`.._torch_impl`).
"""

from __future__ import annotations

import torch

from ..render.backend import Backend
from ..render.background import Background, BackgroundOutput
from .optim import RMSProp


class BackgroundStep:
    """One training step of the background model, in three calls:
    :meth:`render` then :meth:`backward` (the loss's gradient), optionally
    :meth:`add_tv`, then :meth:`update` (RMSProp, which ends the step).

    Between :meth:`backward` and :meth:`update`, ``grad_color`` (L, H, W, 3)
    and ``grad_density`` (L, H, W) hold the step's gradients w.r.t. the raw
    colour coefficients and density (on the kernel: buffers kept between
    steps, valid until :meth:`update` clears them).

    ``backend``: a :class:`~..render.backend.Backend` or its name (``kernel``,
    ``torch`` or ``auto``, resolved at the first render for the model's device).
    """

    def __init__(self, backend: str = "auto"):
        self.backend = backend
        self._impl = None

    @property
    def grad_color(self) -> torch.Tensor | None:
        return None if self._impl is None else self._impl.grad_color

    @property
    def grad_density(self) -> torch.Tensor | None:
        return None if self._impl is None else self._impl.grad_density

    def render(self, bg: Background, origins: torch.Tensor, dirs: torch.Tensor) -> BackgroundOutput:
        """The background (detached) of (B, 3) unit-cube rays (origins in the
        grid's unit-cube frame, unit directions)."""
        if self._impl is None:
            self.backend = Backend.of(self.backend, bg.density.device)
            self._impl = self.backend.ops.BackgroundStep()
        return self._impl.render(bg, origins, dirs)

    def backward(self, grad_rgb: torch.Tensor) -> None:
        """Take ``dL/dB`` (B, 3) of the last :meth:`render` into the gradients."""
        if self._impl is None:
            raise RuntimeError("BackgroundStep.backward needs a render first")
        self._impl.backward(grad_rgb)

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
        if lambda_color > 0 or lambda_density > 0:
            self._impl.add_tv(bg, lambda_color, lambda_density, fraction, generator)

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
        self._impl.update(bg, opt_color, opt_density, lr_color=lr_color, lr_density=lr_density)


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
