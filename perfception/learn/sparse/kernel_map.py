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

    Attributes:
        n_in, n_out: row counts of the input and output sets.
        identity: an offset whose pairs are (i, i) for every row (the centre
            of a submanifold kernel), handled as a plain matmul; -1 if none.
        outputs_disjoint: every output row has at most one pair over all
            offsets (a transposed stride-2 convolution), so results are
            copied, not summed.
    """

    in_idx: list
    out_idx: list
    n_in: int
    n_out: int
    identity: int = -1
    outputs_disjoint: bool = False
    inputs_disjoint: bool = False
    _transposed: KernelMap = field(default=None, repr=False)
    _table: torch.Tensor = field(default=None, repr=False)

    @property
    def volume(self) -> int:
        return len(self.in_idx)

    @property
    def num_pairs(self) -> int:
        n = sum(len(i) for k, i in enumerate(self.in_idx) if k != self.identity)
        return n + (self.n_in if self.identity >= 0 else 0)

    def flat(self) -> tuple[torch.Tensor, torch.Tensor, list]:
        """All pairs as two contiguous int64 arrays (offset by offset) and the
        K + 1 boundaries of each offset's run (what :meth:`table`, which is
        cached, is built from)."""
        bounds = list(accumulate((len(i) for i in self.in_idx), initial=0))
        return (
            torch.cat(self.in_idx).to(torch.int64).contiguous(),
            torch.cat(self.out_idx).to(torch.int64).contiguous(),
            bounds,
        )

    def table(self, module) -> torch.Tensor:
        """(n_out, K) int32: the input row feeding each output row through each
        offset, -1 where none, the identity offset included; built by the C++
        ``module`` (see :mod:`.conv`) and cached."""
        if self._table is None:
            i, o, bounds = self.flat()
            self._table = module.neighbour_table(i, o, bounds, self.n_out, self.identity)
        return self._table

    def transposed(self) -> KernelMap:
        """The map of the transposed operation (outputs become inputs); cached."""
        if self._transposed is None:
            t = KernelMap(
                self.out_idx,
                self.in_idx,
                self.n_out,
                self.n_in,
                self.identity,
                self.inputs_disjoint,
                self.outputs_disjoint,
            )
            t._transposed = self
            self._transposed = t
        return self._transposed


def _pairs_from_table(found: torch.Tensor, n_in: int, n_out: int, identity: int = -1) -> KernelMap:
    """``found`` (K, n_out): input row per offset and output, -1 where none."""
    ins, outs = [], []
    for k in range(found.shape[0]):
        if k == identity:
            ins.append(torch.empty(0, dtype=torch.int64, device=found.device))
            outs.append(torch.empty(0, dtype=torch.int64, device=found.device))
            continue
        o = torch.nonzero(found[k] >= 0).squeeze(1)
        ins.append(found[k, o])
        outs.append(o)
    return KernelMap(ins, outs, n_in, n_out, identity)


def submanifold_map(cs: CoordinateSet, kernel_size: int = 3) -> KernelMap:
    """Kernel map of a submanifold convolution: outputs are the inputs' own sites."""
    offs = kernel_offsets(kernel_size).to(cs.device) * cs.stride
    okeys = torch.tensor([offset_key(o) for o in offs.tolist()], dtype=torch.int64, device=cs.device)
    found = cs.lookup_keys(cs.keys[None, :] + okeys[:, None])  # (K, N): one search for all offsets
    centre = int(torch.nonzero((offs == 0).all(1)).item()) if kernel_size % 2 == 1 else -1
    return _pairs_from_table(found, len(cs), len(cs), identity=centre)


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
        return KernelMap(ins, outs, len(fine), len(coarse), inputs_disjoint=True)
    if kernel_size == 3:
        offs = kernel_offsets(3).to(fine.device) * s
        okeys = torch.tensor([offset_key(o) for o in offs.tolist()], dtype=torch.int64, device=fine.device)
        found = fine.lookup_keys(coarse.keys[None, :] + okeys[:, None])
        return _pairs_from_table(found, len(fine), len(coarse))
    raise ValueError(f"stride-2 convolutions take kernel size 2 or 3, not {kernel_size}")


def transposed_map(coarse: CoordinateSet, fine: CoordinateSet, kernel_size: int = 2) -> KernelMap:
    """Kernel map of a transposed stride-2 convolution from ``coarse`` back to
    exactly the ``fine`` set it was downsampled from."""
    return strided_map(fine, coarse, kernel_size).transposed()
