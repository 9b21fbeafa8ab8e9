"""Rays in world and grid space, and the sample lattice along them.

A ray enters the renderer as a world-space origin and unit direction. In
grid space (``g = world_to_grid @ x``, a similarity: a uniform scale, a
rotation for object cubes turned to the cameras' up, and a shift; directions
are turned with it and renormalised) the ray is clipped to the box
``[-0.5, R - 0.5]^3`` (svox2's bounds) and to ``t >= 0``, and sampled at
``t_k = t_min + k * step`` with ``step`` in voxels (0.5). Every renderer
(reference, PyTorch, fused kernel) uses exactly this lattice.

A box grid (svox2's per-axis radius) has an affine ``world_to_grid``: a
voxel step is then a different length on each ray, and the grid direction
is not the view direction. :class:`GridRays` carries both per ray
(``step_scale``, ``view_dirs``), as svox2's ``delta_scale`` and
``viewdirs`` do; for a cube they are None and every renderer takes the
grid direction and one length per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ...geometry.normalization import grid_axes
from ...shapes import check_shape

STEP = 0.5  #: sample spacing in voxels
STOP_THRESH = 1e-7  #: transmittance below which a ray stops (svox2's stop_thresh)
#: the optical depth at which a ray stops (transmittance :data:`STOP_THRESH`)
MAX_OPTICAL_DEPTH = -math.log(STOP_THRESH)
SIGMA_THRESH = 1e-10  #: samples at or below this density contribute nothing (svox2)


@dataclass(frozen=True)
class RayBatch:
    """World-space rays: ``origins`` (B, 3) and unit ``dirs`` (B, 3), float32."""

    origins: torch.Tensor
    dirs: torch.Tensor

    def __len__(self) -> int:
        return len(self.origins)

    def to(self, device) -> RayBatch:
        return RayBatch(self.origins.to(device), self.dirs.to(device))

    def __getitem__(self, sl) -> RayBatch:
        return RayBatch(self.origins[sl], self.dirs[sl])


@dataclass(frozen=True)
class GridRays:
    """Rays in grid coordinates: ``origins`` (B, 3) in voxels, unit ``dirs``
    (B, 3), and the clipped parameter range ``tmin``/``tmax`` (B,) in voxels
    (``tmin > tmax`` for a ray that misses the grid); ``near_clip``: samples
    start no nearer than this share of the origin's distance to the grid's
    centre (the fused kernel recomputes the range from it)."""

    origins: torch.Tensor
    dirs: torch.Tensor
    tmin: torch.Tensor
    tmax: torch.Tensor
    near_clip: float = 0.0
    #: (B, 3) unit directions the SH are read at, in the cube's turned axes (None: ``dirs``)
    view_dirs: torch.Tensor | None = None
    #: (B,) length of one voxel step along the ray over the cube's voxel (None: 1)
    step_scale: torch.Tensor | None = None

    @property
    def sh_dirs(self) -> torch.Tensor:
        """(B, 3): the directions the SH colour is evaluated at."""
        return self.dirs if self.view_dirs is None else self.view_dirs

    def __len__(self) -> int:
        return len(self.origins)

    def __getitem__(self, sl) -> GridRays:
        def part(x):
            return None if x is None else x[sl]

        return GridRays(
            self.origins[sl],
            self.dirs[sl],
            self.tmin[sl],
            self.tmax[sl],
            self.near_clip,
            part(self.view_dirs),
            part(self.step_scale),
        )

    def to(self, device) -> GridRays:
        def move(x):
            return None if x is None else x.to(device)

        return GridRays(
            *(x.to(device) for x in (self.origins, self.dirs, self.tmin, self.tmax)),
            self.near_clip,
            move(self.view_dirs),
            move(self.step_scale),
        )


def to_grid_space(rays: RayBatch, world_to_grid: np.ndarray, resolution: int, near_clip: float = 0.0) -> GridRays:
    """World rays -> grid coordinates, clipped to the box of an R^3 grid.

    Args:
        rays: (B, 3) world origins and (B, 3) directions (any length).
        world_to_grid: 4x4 (``PlenoxelGrid.world_to_grid``): a similarity,
            or for a box grid ``diag(scale) @ rotation`` (the box's voxels
            per world unit along each turned axis, largest voxel smallest
            scale) and a shift.
        resolution: R.
        near_clip: samples start at ``near_clip`` x the origin's distance to the
            grid's centre (0: at the camera; CO3D's reference uses 0.35 of
            the median camera distance).

    >>> import torch
    >>> m = np.diag([4.0, 4.0, 4.0, 1.0]); m[:3, 3] = 3.5  # [-1, 1]^3 -> an 8^3 grid
    >>> g = to_grid_space(RayBatch(torch.tensor([[0.0, 0, -3]]), torch.tensor([[0.0, 0, 2]])), m, 8)
    >>> g.origins.tolist(), g.dirs.tolist(), g.tmin.tolist(), g.tmax.tolist()
    ([[3.5, 3.5, -8.5]], [[0.0, 0.0, 1.0]], [8.0], [16.0])
    """
    sizes = check_shape("to_grid_space", "rays.origins", rays.origins, ("B", 3))
    check_shape("to_grid_space", "rays.dirs", rays.dirs, ("B", 3), sizes)
    check_shape("to_grid_space", "world_to_grid", np.asarray(world_to_grid), (4, 4))
    m = torch.as_tensor(world_to_grid, dtype=rays.origins.dtype, device=rays.origins.device)
    o = rays.origins @ m[:3, :3].T + m[:3, 3]
    d = rays.dirs @ m[:3, :3].T  # turns (object cubes) and scales the directions
    grid_per_world = d.norm(dim=1, keepdim=True)
    d = d / grid_per_world
    tmin, tmax = box_bounds(o, d, resolution)
    if near_clip > 0:
        tmin = torch.maximum(tmin, near_clip * (o - 0.5 * (resolution - 1)).norm(dim=1))
    view_dirs = step_scale = None
    rotation, scale = grid_axes(world_to_grid)
    if np.ptp(scale) > 1e-9 * scale.max():
        world = rays.dirs.norm(dim=1, keepdim=True)
        turn = torch.as_tensor(rotation, dtype=d.dtype, device=d.device)
        view_dirs = (rays.dirs @ turn.T / world).contiguous()
        # one grid unit is world/grid_per_world long; the cube's voxel (the
        # box's longest) is 1/min(scale)
        step_scale = (float(scale.min()) * world / grid_per_world)[:, 0].contiguous()
    return GridRays(o.contiguous(), d.contiguous(), tmin, tmax, float(near_clip), view_dirs, step_scale)


def box_bounds(o: torch.Tensor, d: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test against [-0.5, R - 0.5]^3, clipped to t >= 0."""
    lo, hi = -0.5, resolution - 0.5
    big = torch.finfo(o.dtype).max / 4
    inv = torch.where(d.abs() > 1e-12, 1.0 / d, torch.full_like(d, big))
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    near = torch.minimum(t1, t2)
    far = torch.maximum(t1, t2)
    # Axes the ray is parallel to: inside the slab constrains nothing, outside excludes.
    par = d.abs() <= 1e-12
    inside = (o >= lo) & (o <= hi)
    near = torch.where(par, torch.where(inside, torch.full_like(o, -big), torch.full_like(o, big)), near)
    far = torch.where(par, torch.where(inside, torch.full_like(o, big), torch.full_like(o, -big)), far)
    tmin = near.amax(1).clamp_min(0.0)
    tmax = far.amin(1)
    return tmin, tmax


def camera_rays(camera, device="cpu") -> RayBatch:
    """All pixel rays of a :class:`~perfception.geometry.camera.Camera`, row-major."""
    r = camera.rays()
    return RayBatch(torch.from_numpy(r.origins).to(device), torch.from_numpy(r.directions).to(device))
