"""The sparse Plenoxel grid: an index grid of links over R^3 voxels and
compact arrays of density and SH coefficients.

Coordinates. World points map into the normalised cube [-1, 1]^3 by the
scene's :class:`~perfception.geometry.normalization.Normalization`, and from
there into grid coordinates ``g = (u + 1) * R / 2 - 0.5``: voxel ``(i, j,
k)`` is centred at integer ``g``, and sits in ``links[i, j, k]`` (x, y, z
order). Values between voxel centres are trilinear; a corner without a
voxel reads 0. As in svox2, sample positions are clamped to ``[0, R - 1]``
before interpolating, so the half voxel outside the outer centres repeats
the border.

Density is per unit length of the normalised cube (svox2's convention for a
scene of radius 1), so one voxel is ``2 / R`` long and a step of half a
voxel has ``delta = 1 / R``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ...geometry.normalization import Normalization
from ...geometry.occupancy import OccupancyGrid, dilate_dense
from ...geometry.voxel_index import linear_index
from .sh import SH_CHANNELS

#: Cells grouped per empty-space-skipping block edge.
BLOCK = 8

_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.int64)


@dataclass(eq=False)
class PlenoxelGrid:
    """A sparse Plenoxel grid.

    Attributes:
        resolution: R; the grid has R^3 voxels over [-1, 1]^3.
        links: (R, R, R) int32 row of each voxel in the data arrays, -1 where empty.
        coords: (N, 3) int64 grid index of each data row (the inverse of ``links``),
            contiguous, rows in row-major order of the grid (every constructor
            goes through :meth:`from_coords` or :meth:`_from_sorted`).
        density: (N,) float32 raw density (ReLU is applied when rendering).
        sh: (N, 27) float32 SH coefficients, channel-major.
        normalization: world -> [-1, 1]^3 similarity.
    """

    resolution: int
    links: torch.Tensor
    coords: torch.Tensor
    density: torch.Tensor
    sh: torch.Tensor
    normalization: Normalization
    _cache: dict = field(default_factory=dict, repr=False)

    # -- construction ---------------------------------------------------------
    @staticmethod
    def from_coords(
        resolution: int,
        coords,
        normalization: Normalization,
        density: float = 0.1,
        sh: torch.Tensor | None = None,
        dens: torch.Tensor | None = None,
    ) -> PlenoxelGrid:
        """A grid with voxels at ``coords`` (N, 3), constant ``density`` (or the
        given ``dens`` values) and zero (grey) SH unless ``sh`` is given."""
        c = torch.as_tensor(np.asarray(coords), dtype=torch.int64).reshape(-1, 3)
        r = int(resolution)
        if len(c) and (int(c.min()) < 0 or int(c.max()) >= r):
            raise ValueError("voxel coordinates outside the grid")
        flat = linear_index(c, r)
        n = len(c)
        d = torch.full((n,), float(density), dtype=torch.float32) if dens is None else torch.as_tensor(dens)
        s = torch.zeros(n, SH_CHANNELS, dtype=torch.float32) if sh is None else torch.as_tensor(sh)
        if n > 1 and not bool((flat[1:] > flat[:-1]).all()):
            flat, order = torch.sort(flat)
            if bool((flat[1:] == flat[:-1]).any()):
                raise ValueError("voxel coordinates repeat")
            c, d, s = c[order], d[order], s[order]  # indexing copies
        else:  # already in row order: one copy, so the grid never shares the caller's tensors
            d, s = d.clone(), s.clone()
        return PlenoxelGrid._from_sorted(r, c, flat, d.to(torch.float32), s.to(torch.float32), normalization)

    @staticmethod
    def _from_sorted(
        r: int, coords: torch.Tensor, flat: torch.Tensor, density: torch.Tensor, sh: torch.Tensor, normalization
    ) -> PlenoxelGrid:
        """A grid that takes ``coords`` (N, 3) int64 in row order, their row-major
        indices ``flat`` (N,) and the values (no copies of the values)."""
        links = torch.full((r * r * r,), -1, dtype=torch.int32)
        links[flat] = torch.arange(len(coords), dtype=torch.int32)
        # np.argwhere gives column-major coordinates; the kernels want rows, and
        # a view here would be copied by every TV call instead of once.
        return PlenoxelGrid(r, links.view(r, r, r), coords.contiguous(), density, sh, normalization)

    @staticmethod
    def dense(resolution: int, normalization: Normalization, density: float = 0.1) -> PlenoxelGrid:
        r = int(resolution)
        g = torch.arange(r)
        coords = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
        return PlenoxelGrid.from_coords(r, coords, normalization, density)

    @staticmethod
    def from_occupancy(occ: OccupancyGrid, density: float = 0.1, resolution: int | None = None) -> PlenoxelGrid:
        """The voxels an init grid marks (density ``density``, grey SH); at
        another ``resolution`` the occupied voxels are resampled by nearest centre."""
        if resolution is None or resolution == occ.resolution:
            return PlenoxelGrid.from_coords(occ.resolution, occ.indices.astype(np.int64), occ.normalization, density)
        world = occ.centers_world()
        sub = OccupancyGrid.from_points(world, occ.normalization, resolution, occ.source_voxel_m).dilated(1)
        return PlenoxelGrid.from_coords(resolution, sub.indices.astype(np.int64), occ.normalization, density)

    # -- geometry -------------------------------------------------------------
    @property
    def num_voxels(self) -> int:
        return len(self.coords)

    @property
    def device(self) -> torch.device:
        return self.density.device

    @property
    def world_to_grid(self) -> np.ndarray:
        return self.normalization.world_to_grid(self.resolution)

    @property
    def delta(self) -> float:
        """Density-scale length of one grid voxel (2 / R)."""
        return 2.0 / self.resolution

    def to(self, device) -> PlenoxelGrid:
        return PlenoxelGrid(
            self.resolution,
            self.links.to(device),
            self.coords.to(device),
            self.density.to(device),
            self.sh.to(device),
            self.normalization,
        )

    def with_data(self, density: torch.Tensor, sh: torch.Tensor) -> PlenoxelGrid:
        """Same voxels, new values (caches kept: they depend on the voxels only)."""
        return PlenoxelGrid(self.resolution, self.links, self.coords, density, sh, self.normalization, self._cache)

    def cell_occupancy(self) -> torch.Tensor:
        """(R-1)^3 uint8: 1 where a cell (the cube between 8 voxel centres) has a voxel at a corner."""
        if "cells" not in self._cache:
            occ = (self.links >= 0).to(torch.uint8)
            cells = torch.zeros((self.resolution - 1,) * 3, dtype=torch.uint8, device=occ.device)
            for i, j, k in _CORNERS.tolist():
                cells |= occ[i : self.resolution - 1 + i, j : self.resolution - 1 + j, k : self.resolution - 1 + k]
            self._cache["cells"] = cells.contiguous()
        return self._cache["cells"]

    def block_occupancy(self) -> torch.Tensor:
        """ceil((R-1)/8)^3 uint8: 1 where any cell of an 8^3 block is occupied."""
        if "blocks" not in self._cache:
            cells = self.cell_occupancy()
            n = -(-(self.resolution - 1) // BLOCK)
            pad = n * BLOCK - (self.resolution - 1)
            c = torch.nn.functional.pad(cells, (0, pad, 0, pad, 0, pad))
            b = c.view(n, BLOCK, n, BLOCK, n, BLOCK).amax(dim=(1, 3, 5))
            self._cache["blocks"] = b.contiguous()
        return self._cache["blocks"]

    # -- interpolation ------------------------------------------------------
    def corner_rows(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows (M, 8) of the 8 corners around grid positions (M, 3) (-1 where
        no voxel) and their trilinear weights (M, 8), after clamping."""
        r = self.resolution
        p = pos.clamp(0.0, r - 1.0)
        lo = torch.clamp(p.floor().long(), max=r - 2)
        f = p - lo.to(p.dtype)
        corners = lo[:, None, :] + _CORNERS.to(lo.device)[None]
        rows = self.links[corners[..., 0], corners[..., 1], corners[..., 2]].long()
        w = torch.where(_CORNERS.to(lo.device)[None].bool(), f[:, None, :], 1 - f[:, None, :]).prod(-1)
        return rows, w

    def interpolate(
        self, pos: torch.Tensor, density: torch.Tensor | None = None, sh: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Trilinear raw density (M,) and SH (M, 27) at grid positions (M, 3);
        differentiable in ``density`` and ``sh`` (default: the grid's)."""
        density = self.density if density is None else density
        sh = self.sh if sh is None else sh
        safe, w = self._present_corners(pos)
        sig = (density[safe] * w).sum(1)
        shv = (sh[safe] * w[..., None]).sum(1)
        return sig, shv

    def _present_corners(self, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Corner rows (M, 8) with empty corners pointed at row 0, and their
        trilinear weights (M, 8) with empty corners weighted 0."""
        rows, w = self.corner_rows(pos)
        return rows.clamp(min=0), w * (rows >= 0).to(w.dtype)

    # -- editing ------------------------------------------------------------
    def select(self, keep: torch.Tensor) -> PlenoxelGrid:
        """The grid with only the voxels where ``keep`` (N,) bool is true."""
        keep = keep.to(torch.bool)
        c = self.coords[keep].cpu()  # a subset of rows in row order stays in row order
        r = self.resolution
        flat = linear_index(c, r)
        return PlenoxelGrid._from_sorted(
            r, c, flat, self.density[keep].cpu(), self.sh[keep].cpu(), self.normalization
        ).to(self.device)

    def resample(
        self, resolution: int, threshold: float | None = None, dilate: int = 2, chunk: int = 1 << 16
    ) -> PlenoxelGrid:
        """Trilinearly resample onto an R'^3 grid (the svox2 upsample).

        Candidate voxels are the new voxels within the old occupied region;
        those whose interpolated density reaches ``threshold`` (all if None)
        are kept, the kept set is dilated ``dilate`` times by 3x3x3, and every
        kept voxel takes the interpolated values at its centre.
        """
        r2 = int(resolution)
        scale = r2 / self.resolution
        span = max(1, int(np.floor(scale + 1e-9)))
        offs = np.stack(np.meshgrid(*(np.arange(span),) * 3, indexing="ij"), -1).reshape(-1, 3)
        # Candidates: the new voxels whose centres lie inside an old voxel's cube
        # (the dilation below reaches the rest of the trilinear support). Made,
        # tested and marked chunk by chunk on a dense bool grid, and the SH
        # interpolated only for the voxels kept: an upsample from a dense 128^3
        # has 16 M candidates, whose SH alone would take 1.7 GB.
        occ = np.zeros((r2, r2, r2), dtype=bool)
        old = self.coords.cpu().numpy()
        for s in range(0, len(old), chunk):
            lo = np.ceil(old[s : s + chunk] * scale - 0.5).astype(np.int64)
            cand = (lo[:, None, :] + offs[None]).reshape(-1, 3)
            cand = cand[np.all((cand >= 0) & (cand < r2), axis=1)]
            if threshold is not None:
                sig = self._interpolate_density(self._positions(cand, scale))
                cand = cand[(sig >= threshold).cpu().numpy()]
            occ[cand[:, 0], cand[:, 1], cand[:, 2]] = True
        if dilate > 0:
            occ = dilate_dense(occ, dilate)
        kept = torch.from_numpy(np.argwhere(occ).astype(np.int64))  # row order
        del occ
        n = len(kept)
        density = torch.empty(n, dtype=torch.float32, device=self.device)
        sh = torch.empty(n, SH_CHANNELS, dtype=torch.float32, device=self.device)
        with torch.no_grad():
            for s in range(0, n, chunk):
                density[s : s + chunk], sh[s : s + chunk] = self.interpolate(
                    self._positions(kept[s : s + chunk].numpy(), scale)
                )
        flat = (kept[:, 0] * r2 + kept[:, 1]) * r2 + kept[:, 2]
        return PlenoxelGrid._from_sorted(r2, kept, flat, density.cpu(), sh.cpu(), self.normalization).to(self.device)

    def _positions(self, coords: np.ndarray, scale: float) -> torch.Tensor:
        """Old-grid positions (M, 3) of new-grid voxel centres ``coords``."""
        return torch.from_numpy((coords + 0.5) / scale - 0.5).to(self.device, torch.float32)

    def _interpolate_density(self, pos: torch.Tensor) -> torch.Tensor:
        """Trilinear raw density (M,) alone (no SH gathered)."""
        safe, w = self._present_corners(pos)
        with torch.no_grad():
            return (self.density[safe] * w).sum(1)

    def prune(self, threshold: float, dilate: int = 2) -> PlenoxelGrid:
        """Keep voxels with raw density >= ``threshold`` and their ``dilate``-step
        3x3x3 neighbourhood (the ScanNet recipe's prune-only pass)."""
        return (
            self.resample(self.resolution, threshold, dilate) if dilate > 0 else self.select(self.density >= threshold)
        )
