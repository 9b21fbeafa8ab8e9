"""The coordinate manager: one per input batch, shared by every layer of a
network, so each coordinate set and kernel map is built once per forward."""

from __future__ import annotations

import torch

from .coords import CoordinateSet
from .kernel_map import KernelMap, downsample_coordinates, strided_map, submanifold_map


class CoordinateManager:
    """Caches coordinate sets (by id), their downsampled children and kernel maps."""

    def __init__(self):
        self._sets: dict[int, CoordinateSet] = {}
        self._down: dict[int, int] = {}
        self._maps: dict[tuple, KernelMap] = {}

    def add(self, coords: torch.Tensor, stride: int = 1, parent: CoordinateSet | None = None) -> CoordinateSet:
        cs = CoordinateSet.build(coords, stride, parent, id=len(self._sets))
        self._sets[cs.id] = cs
        return cs

    def downsample(self, cs: CoordinateSet) -> tuple[CoordinateSet, torch.Tensor]:
        """The set at twice the stride (cached) and the fine-to-coarse row map."""
        if cs.id in self._down:
            coarse = self._sets[self._down[cs.id]]
            return coarse, self._maps[("inverse", cs.id)]
        coords, inverse = downsample_coordinates(cs, 2)
        coarse = self.add(coords, cs.stride * 2, parent=cs)
        self._down[cs.id] = coarse.id
        self._maps[("inverse", cs.id)] = inverse
        return coarse, inverse

    def submanifold_map(self, cs: CoordinateSet, kernel_size: int = 3) -> KernelMap:
        key = ("subm", cs.id, kernel_size)
        if key not in self._maps:
            self._maps[key] = submanifold_map(cs, kernel_size)
        return self._maps[key]

    def strided_map(self, fine: CoordinateSet, coarse: CoordinateSet, kernel_size: int) -> KernelMap:
        key = ("down", fine.id, coarse.id, kernel_size)
        if key not in self._maps:
            self._maps[key] = strided_map(fine, coarse, kernel_size)
        return self._maps[key]

    def transposed_map(self, coarse: CoordinateSet, fine: CoordinateSet, kernel_size: int = 2) -> KernelMap:
        return self.strided_map(fine, coarse, kernel_size).transposed()

    @property
    def num_maps(self) -> int:
        return sum(1 for k in self._maps if k[0] != "inverse")
