"""Coordinate hashing: integer voxel coordinates packed into int64 keys,
kept sorted for lookup by binary search.

A coordinate is ``(batch, x, y, z)``. Packing puts 15 bits of batch and 16
bits of each spatial axis (offset by 2^15, so -32768..32767) into one int64;
a neighbour at ``(dx, dy, dz)`` is then ``key + dx*2^32 + dy*2^16 + dz``,
valid as long as the neighbour stays in range, so all neighbours of all
voxels are looked up with one ``searchsorted`` on the sorted keys. This is
the sort/search design of MinkowskiEngine's CPU coordinate map, in torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

AXIS_BITS = 16
BIAS = 1 << (AXIS_BITS - 1)
MAX_BATCH = (1 << 15) - 1
#: Coordinates stay this far inside the packable range, so that adding a
#: kernel offset to a key never carries into the neighbouring field.
MARGIN = 256
LIMIT = BIAS - MARGIN


def pack(coords: torch.Tensor) -> torch.Tensor:
    """(N, 4) int coordinates ``(b, x, y, z)`` -> (N,) int64 keys (order-preserving)."""
    c = coords.to(torch.int64)
    if len(c) and (
        c[:, 1:].min() < -LIMIT or c[:, 1:].max() >= LIMIT or c[:, 0].min() < 0 or c[:, 0].max() > MAX_BATCH
    ):
        raise ValueError(f"sparse coordinates must lie in [{-LIMIT}, {LIMIT}) with batch in [0, {MAX_BATCH}]")
    return (((c[:, 0] << AXIS_BITS) | (c[:, 1] + BIAS)) << AXIS_BITS | (c[:, 2] + BIAS)) << AXIS_BITS | (c[:, 3] + BIAS)


def unpack(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pack`: (N,) int64 -> (N, 4) int32."""
    mask = (1 << AXIS_BITS) - 1
    z = (keys & mask) - BIAS
    y = ((keys >> AXIS_BITS) & mask) - BIAS
    x = ((keys >> (2 * AXIS_BITS)) & mask) - BIAS
    b = keys >> (3 * AXIS_BITS)
    return torch.stack([b, x, y, z], 1).to(torch.int32)


def offset_key(offset) -> int:
    """The key difference of a spatial offset ``(dx, dy, dz)``."""
    dx, dy, dz = (int(v) for v in offset)
    return (dx << (2 * AXIS_BITS)) + (dy << AXIS_BITS) + dz


def unique_coordinates(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique rows of (N, 4) coordinates (sorted by key) and the inverse map
    (N,) from each input row to its unique row."""
    keys = pack(coords)
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    return unpack(uniq), inverse


@dataclass(eq=False)
class CoordinateSet:
    """A set of unique voxel coordinates at one tensor stride, with lookup.

    Attributes:
        coords: (N, 4) int32 ``(b, x, y, z)``, spatial values multiples of ``stride``.
        stride: the tensor stride (1 at input resolution, 2 after one
            stride-2 convolution, ...).
        keys: (N,) int64 packed keys in ``coords`` order.
        sorted_keys, order: ``sorted_keys[i] == keys[order[i]]``.
        parent: the finer set this one was downsampled from (for transposed
            convolutions), or None.
    """

    coords: torch.Tensor
    stride: int
    keys: torch.Tensor
    sorted_keys: torch.Tensor
    order: torch.Tensor
    parent: CoordinateSet | None = None
    id: int = -1

    @staticmethod
    def build(
        coords: torch.Tensor, stride: int = 1, parent: CoordinateSet | None = None, id: int = -1
    ) -> CoordinateSet:
        """Index unique coordinates (raises if any row repeats)."""
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"coordinates must be (N, 4) (batch, x, y, z), got {tuple(coords.shape)}")
        coords = coords.to(torch.int32).contiguous()
        keys = pack(coords)
        sorted_keys, order = torch.sort(keys)
        if len(keys) > 1 and bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
            raise ValueError("coordinates repeat: merge duplicates first (voxelize or unique_coordinates)")
        return CoordinateSet(coords, int(stride), keys, sorted_keys, order, parent, id)

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def lookup_keys(self, query: torch.Tensor) -> torch.Tensor:
        """Row index of each query key, or -1 where absent (any shape)."""
        if len(self.sorted_keys) == 0:
            return torch.full_like(query, -1)
        pos = torch.searchsorted(self.sorted_keys, query).clamp_(max=len(self.sorted_keys) - 1)
        hit = self.sorted_keys[pos] == query
        return torch.where(hit, self.order[pos], torch.full_like(pos, -1))

    def lookup(self, coords: torch.Tensor) -> torch.Tensor:
        """Row index of each (M, 4) coordinate, or -1 where absent."""
        return self.lookup_keys(pack(coords))

    @property
    def batch_size(self) -> int:
        return int(self.coords[:, 0].max()) + 1 if len(self) else 0
