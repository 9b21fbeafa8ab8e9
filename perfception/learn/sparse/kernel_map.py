"""Kernel maps: for each kernel offset, which input rows feed which output rows.

Kernel offsets are ordered with x slowest and z fastest: for kernel size 3,
offset index ``9*(dx+1) + 3*(dy+1) + (dz+1)``; for kernel size 2 (the
stride-2 down/up convolutions), ``4*dx + 2*dy + dz`` with d in {0, 1}. A
weight tensor ``(K, C_in, C_out)`` is indexed the same way, which matches a
dense ``conv3d`` weight ``w[c_out, c_in, kx, ky, kz]`` as
``W[k] = w[:, :, kx, ky, kz].T``.

All offsets are in units of the input's tensor stride ``s``: a submanifold
kernel-3 convolution at stride s reads the voxels ``s`` apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import accumulate, product

import torch

from .coords import CoordinateSet, offset_key, pack, unpack


def kernel_offsets(kernel_size: int) -> torch.Tensor:
    """(K, 3) int64 offsets of a cubic kernel (see the module docstring)."""
    if kernel_size == 1:
        r = [0]
    elif kernel_size == 2:
        r = [0, 1]
    elif kernel_size == 3:
        r = [-1, 0, 1]
    else:
        raise ValueError(f"kernel size {kernel_size} is not supported (1, 2 or 3)")
    return torch.tensor(list(product(r, r, r)), dtype=torch.int64)


@dataclass(eq=False)
class KernelMap:
    """Row pairs per offset: output ``out_idx[k][j]`` gets input ``in_idx[k][j]`` through ``W[k]``.

    A map is held in one of two equivalent forms and the other is derived
    on first use (and cached): per-offset pair lists (what the PyTorch path
    walks) or the (n_out, K) neighbour table (what the fused kernel reads).
    Maps found by key lookup start as the table, so on the kernel path no
    pair list is ever built.

    Attributes:
        n_in, n_out: row counts of the input and output sets.
        identity: an offset whose pairs are (i, i) for every row (the centre
            of a submanifold kernel), handled as a plain matmul; -1 if none.
        outputs_disjoint: every output row has at most one pair over all
            offsets (a transposed stride-2 convolution), so results are
            copied, not summed.
        inputs_disjoint: every input row has at most one pair (a kernel-2
            stride-2 convolution).
        mirrored: offset k and offset K - 1 - k are opposite (a kernel-3
            map), so the transposed map of a map from a set to itself is
            this one with its table's columns reversed.
    """

    n_in: int
    n_out: int
    identity: int = -1
    outputs_disjoint: bool = False
    inputs_disjoint: bool = False
    mirrored: bool = False
    _pairs: tuple = field(default=None, repr=False)
    _found: torch.Tensor = field(default=None, repr=False)
    _transposed: KernelMap = field(default=None, repr=False)
    _table: torch.Tensor = field(default=None, repr=False)

    @staticmethod
    def from_pairs(in_idx: list, out_idx: list, n_in: int, n_out: int, **flags) -> KernelMap:
        """From per-offset lists of input rows and the output rows they feed."""
        return KernelMap(n_in, n_out, _pairs=(list(in_idx), list(out_idx)), **flags)

    @staticmethod
    def from_found(found: torch.Tensor, n_in: int, n_out: int, **flags) -> KernelMap:
        """From ``found`` (K, n_out): the input row per offset and output, -1
        where none (the identity offset's row included)."""
        return KernelMap(n_in, n_out, _found=found, **flags)

    def _ensure_pairs(self) -> tuple:
        if self._pairs is None:
            found, ins, outs = self._found, [], []
            for k in range(found.shape[0]):
                if k == self.identity:  # the plain matmul: no pairs
                    o = torch.empty(0, dtype=torch.int64, device=found.device)
                else:
                    o = torch.nonzero(found[k] >= 0).squeeze(1)
                ins.append(found[k, o].to(torch.int64))
                outs.append(o)
            self._pairs = (ins, outs)
        return self._pairs

    @property
    def in_idx(self) -> list:
        return self._ensure_pairs()[0]

    @property
    def out_idx(self) -> list:
        return self._ensure_pairs()[1]

    @property
    def volume(self) -> int:
        return len(self._pairs[0]) if self._pairs is not None else self._found.shape[0]

    @property
    def num_pairs(self) -> int:
        if self._pairs is None:
            return int((self._found >= 0).sum())
        n = sum(len(i) for k, i in enumerate(self.in_idx) if k != self.identity)
        return n + (self.n_in if self.identity >= 0 else 0)

    def flat(self) -> tuple[torch.Tensor, torch.Tensor, list]:
        """All pairs as two contiguous int64 arrays (offset by offset) and the
        K + 1 boundaries of each offset's run (what :meth:`table` is built
        from when the map is held as pairs)."""
        bounds = list(accumulate((len(i) for i in self.in_idx), initial=0))
        return (
            torch.cat(self.in_idx).to(torch.int64).contiguous(),
            torch.cat(self.out_idx).to(torch.int64).contiguous(),
            bounds,
        )

    def table(self, module) -> torch.Tensor:
        """(n_out, K) int32: the input row feeding each output row through each
        offset, -1 where none, the identity offset included; cached. From
        the lookup's table directly, else built by the C++ ``module`` (see
        :mod:`.conv`) from the pairs."""
        if self._table is None:
            if self._found is not None:
                self._table = self._found.t().to(torch.int32).contiguous()
            else:
                i, o, bounds = self.flat()
                self._table = module.neighbour_table(i, o, bounds, self.n_out, self.identity)
        return self._table

    def transposed(self) -> KernelMap:
        """The map of the transposed operation (outputs become inputs); cached."""
        if self._transposed is None:
            flags = dict(
                identity=self.identity,
                outputs_disjoint=self.inputs_disjoint,
                inputs_disjoint=self.outputs_disjoint,
                mirrored=self.mirrored,
            )
            if self.mirrored and self.n_in == self.n_out and self._found is not None:
                # Through offset -d, row j reaches the row that reaches j through d.
                t = KernelMap.from_found(self._found.flip(0), self.n_out, self.n_in, **flags)
            else:
                t = KernelMap.from_pairs(self.out_idx, self.in_idx, self.n_out, self.n_in, **flags)
            t._transposed = self
            self._transposed = t
        return self._transposed


def submanifold_map(cs: CoordinateSet, kernel_size: int = 3) -> KernelMap:
    """Kernel map of a submanifold convolution: outputs are the inputs' own sites."""
    offs = kernel_offsets(kernel_size).to(cs.device) * cs.stride
    okeys = torch.tensor([offset_key(o) for o in offs.tolist()], dtype=torch.int64, device=cs.device)
    odd = kernel_size % 2 == 1
    if odd:
        # Offsets k and K - 1 - k are opposite: row r reaches j through d
        # exactly when j reaches r through -d, so the first half (and the
        # centre) are searched and the second half is scattered from them.
        K, half = len(okeys), len(okeys) // 2
        found = torch.full((K, len(cs)), -1, dtype=torch.int64, device=cs.device)
        found[: half + 1] = cs.lookup_keys(cs.keys[None, :] + okeys[: half + 1, None])
        k, r = torch.nonzero(found[:half] >= 0, as_tuple=True)
        found[K - 1 - k, found[k, r]] = r
    else:
        found = cs.lookup_keys(cs.keys[None, :] + okeys[:, None])  # (K, N): one search for all offsets
    centre = int(torch.nonzero((offs == 0).all(1)).item()) if odd else -1
    return KernelMap.from_found(found, len(cs), len(cs), identity=centre, mirrored=odd)


def downsample_coordinates(cs: CoordinateSet, factor: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Coordinates at ``factor`` x the stride: each voxel rounded down to the
    coarser lattice; returns the unique coarse coords and, per input row,
    its coarse row."""
    s = cs.stride * factor
    c = cs.coords.to(torch.int64).clone()
    c[:, 1:] = torch.div(c[:, 1:], s, rounding_mode="floor") * s
    uniq, inverse = torch.unique(pack(c), sorted=True, return_inverse=True)
    return unpack(uniq), inverse


def strided_map(fine: CoordinateSet, coarse: CoordinateSet, kernel_size: int) -> KernelMap:
    """Kernel map of a stride-2 convolution from ``fine`` (stride s) to
    ``coarse`` (stride 2s, the downsampled set).

    Kernel 2 covers each coarse voxel's 8 children (offsets {0, 1}^3 * s), so
    every fine voxel feeds exactly one coarse voxel; kernel 3 is centred on the
    coarse voxel (offsets {-1, 0, 1}^3 * s), as in MinkowskiEngine.
    """
    s = fine.stride
    if coarse.stride != 2 * s:
        raise ValueError(f"a stride-2 map goes from stride {s} to {2 * s}, not {coarse.stride}")
    if kernel_size == 2:
        c = fine.coords.to(torch.int64)
        base = c.clone()
        base[:, 1:] = torch.div(c[:, 1:], 2 * s, rounding_mode="floor") * (2 * s)
        d = (c[:, 1:] - base[:, 1:]) // s
        k = d[:, 0] * 4 + d[:, 1] * 2 + d[:, 2]
        out_row = coarse.lookup(base)
        if bool((out_row < 0).any()):
            raise ValueError("the coarse set does not cover the fine set")
        ins, outs = [], []
        for kk in range(8):
            i = torch.nonzero(k == kk).squeeze(1)
            ins.append(i)
            outs.append(out_row[i])
        return KernelMap.from_pairs(ins, outs, len(fine), len(coarse), inputs_disjoint=True)
    if kernel_size == 3:
        offs = kernel_offsets(3).to(fine.device) * s
        okeys = torch.tensor([offset_key(o) for o in offs.tolist()], dtype=torch.int64, device=fine.device)
        found = fine.lookup_keys(coarse.keys[None, :] + okeys[:, None])
        return KernelMap.from_found(found, len(fine), len(coarse))
    raise ValueError(f"stride-2 convolutions take kernel size 2 or 3, not {kernel_size}")


def transposed_map(coarse: CoordinateSet, fine: CoordinateSet, kernel_size: int = 2) -> KernelMap:
    """Kernel map of a transposed stride-2 convolution from ``coarse`` back to
    exactly the ``fine`` set it was downsampled from."""
    return strided_map(fine, coarse, kernel_size).transposed()
