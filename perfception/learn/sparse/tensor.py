"""The sparse tensor: features on a set of integer voxel coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .coords import CoordinateSet, unique_coordinates
from .manager import CoordinateManager


@dataclass(eq=False)
class SparseTensor:
    """Features ``feats`` (N, C) on the voxels of ``coords`` (a
    :class:`CoordinateSet`: (N, 4) ``(batch, x, y, z)`` at a tensor stride),
    sharing a :class:`CoordinateManager` with every tensor derived from it."""

    feats: torch.Tensor
    coords: CoordinateSet
    manager: CoordinateManager

    @staticmethod
    def from_coords(
        coords: torch.Tensor, feats: torch.Tensor, manager: CoordinateManager | None = None
    ) -> SparseTensor:
        """A stride-1 tensor from unique (N, 4) integer coordinates and (N, C) features."""
        if len(coords) != len(feats):
            raise ValueError(f"{len(coords)} coordinates but {len(feats)} feature rows")
        manager = manager or CoordinateManager()
        return SparseTensor(feats, manager.add(coords.to(feats.device), 1), manager)

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """Same voxels, new features."""
        if len(feats) != len(self.coords):
            raise ValueError(f"{len(feats)} feature rows for {len(self.coords)} voxels")
        return SparseTensor(feats, self.coords, self.manager)

    @property
    def stride(self) -> int:
        return self.coords.stride

    @property
    def C(self) -> torch.Tensor:
        """(N, 4) int32 coordinates."""
        return self.coords.coords

    @property
    def F(self) -> torch.Tensor:
        return self.feats

    @property
    def batch_index(self) -> torch.Tensor:
        return self.coords.coords[:, 0].long()

    @property
    def batch_size(self) -> int:
        return self.coords.batch_size

    def __len__(self) -> int:
        return len(self.feats)


def batch_coordinates(coords_list: list, feats_list: list) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack per-sample (N_i, 3) integer coordinates and (N_i, C) features
    into (sum N_i, 4) ``(batch, x, y, z)`` coordinates and concatenated features."""
    cs, fs = [], []
    for b, (c, f) in enumerate(zip(coords_list, feats_list)):
        c = torch.as_tensor(c, dtype=torch.int32)
        cs.append(torch.cat([torch.full((len(c), 1), b, dtype=torch.int32), c], 1))
        fs.append(torch.as_tensor(f))
    return torch.cat(cs), torch.cat(fs)


__all__ = ["SparseTensor", "batch_coordinates", "unique_coordinates"]
