"""Points <-> voxels: quantise point clouds into sparse-tensor inputs, and
carry voxel predictions back to the points."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .coords import pack, unpack


@dataclass(frozen=True)
class Voxelization:
    """The result of :func:`voxelize`.

    Attributes:
        coords: (M, 4) int32 ``(batch, x, y, z)`` voxel coordinates (sorted by key).
        feats: (M, C) mean feature of each voxel's points (or None).
        labels: (M,) int64 majority label per voxel (or None).
        inverse: (N,) voxel row of each input point (for :func:`devoxelize`).
        counts: (M,) points per voxel.
    """

    coords: torch.Tensor
    feats: torch.Tensor | None
    labels: torch.Tensor | None
    inverse: torch.Tensor
    counts: torch.Tensor


def voxelize(
    points: torch.Tensor,
    voxel_size: float,
    feats: torch.Tensor | None = None,
    labels: torch.Tensor | None = None,
    batch: torch.Tensor | None = None,
    ignore_label: int = 255,
) -> Voxelization:
    """Quantise (N, 3) points (world units) into voxels of ``voxel_size``.

    Voxel ``floor(p / voxel_size)``; features are averaged; the label is the
    most frequent non-ignored label among the voxel's points (ties go to the
    smaller label), ``ignore_label`` only if all its points are ignored.
    ``batch`` (N,) gives each point's batch element (default 0).
    """
    q = torch.floor(points / voxel_size).to(torch.int64)
    b = torch.zeros(len(points), dtype=torch.int64, device=points.device) if batch is None else batch.to(torch.int64)
    keys = pack(torch.cat([b[:, None], q], 1))
    uniq, inverse, counts = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
    m = len(uniq)
    vf = None
    if feats is not None:
        vf = feats.new_zeros(m, feats.shape[1]).index_add_(0, inverse, feats) / counts[:, None].to(feats.dtype)
    vl = None
    if labels is not None:
        vl = majority_label(inverse, labels.to(torch.int64), m, ignore_label)
    return Voxelization(unpack(uniq), vf, vl, inverse, counts)


def majority_label(group: torch.Tensor, labels: torch.Tensor, n_groups: int, ignore_label: int = 255) -> torch.Tensor:
    """(n_groups,) most frequent non-ignored label per group (ties -> smaller label)."""
    out = torch.full((n_groups,), ignore_label, dtype=torch.int64, device=labels.device)
    ok = labels != ignore_label
    if not bool(ok.any()):
        return out
    g, lab = group[ok], labels[ok]
    span = int(lab.max()) + 1
    pair, cnt = torch.unique(g * span + lab, return_counts=True)
    pg, pl = pair // span, pair % span
    # Sort by (group, -count, label) and keep each group's first row.
    order = torch.argsort(pl, stable=True)
    order = order[torch.argsort(-cnt[order], stable=True)]
    order = order[torch.argsort(pg[order], stable=True)]
    first = torch.ones(len(order), dtype=torch.bool, device=labels.device)
    first[1:] = pg[order][1:] != pg[order][:-1]
    sel = order[first]
    out[pg[sel]] = pl[sel]
    return out


def devoxelize(voxel_values: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """Per-point values from per-voxel values (the inverse map of :func:`voxelize`)."""
    return voxel_values[inverse]
