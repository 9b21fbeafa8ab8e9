"""Data-parallel training on ``torch.distributed``: N ranks (processes, on
one machine or several) train one model on shares of each batch.

``torchrun --nproc-per-node N apps/segment.py train ...`` (or
``classify.py train``) starts N ranks; each reads ``RANK``, ``WORLD_SIZE``
and ``LOCAL_RANK`` from the environment (:func:`from_env`) and joins the
process group: gloo on CPU, NCCL on CUDA (each rank on GPU ``LOCAL_RANK``).
Several machines: ``torchrun --nnodes M --node-rank I --rdzv-backend c10d
--rdzv-endpoint HOST:PORT --nproc-per-node N ...`` on each (README).

One step, on every rank:

1. The global batch (``batch_size`` scenes or images) is drawn from the
   run's generator, which every rank seeds alike, so every rank draws the
   same; rank ``r`` takes positions ``r, r + N, ...`` (:meth:`Ranks.share`).
   Each position's augmentation has its own generator, seeded by (seed,
   step, position), so a sample looks the same whichever rank draws it.
2. Batch norm uses the statistics of the whole global batch
   (:func:`synced_batch_norm`, as ``SyncBatchNorm``: the per-channel sums
   of x and x^2 and the count are all-reduced forward, the sums of the
   gradient terms backward), for our sparse batch norm and for the 2D
   networks' ``BatchNorm2d`` alike (:func:`convert_sync_batch_norm`).
3. Each rank's loss is its share's sum over the global count
   (:meth:`Ranks.global_mean`), and the gradients are summed across ranks
   (:meth:`Ranks.sum_gradients`): the step is the single-process step on
   the global batch, to rounding (tested in float64 at 1e-6).

Rank 0 alone writes the run folder (checkpoints, log, model, metrics);
every rank reads the checkpoint on ``--resume``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from .sparse.modules import update_weight


@dataclass(frozen=True)
class Ranks:
    """This process's place among the ranks of a run (one rank, world 1, when not distributed)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def share(self, items):
        """This rank's positions of a global batch: ``[(position, item)]``."""
        return [(k, x) for k, x in enumerate(items) if k % self.world == self.rank]

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` summed over the ranks (a copy; ``t`` itself when alone)."""
        if not self.active:
            return t
        t = t.detach().clone()
        dist.all_reduce(t)
        return t

    def global_mean(self, local_sum: torch.Tensor, local_count) -> tuple[torch.Tensor, float]:
        """(``local_sum`` / the count over all ranks, to back-propagate; the
        global mean, to log)."""
        count = torch.as_tensor(float(local_count), dtype=torch.float64, device=local_sum.device)
        total = float(self.all_sum(count))
        loss = local_sum / max(total, 1.0)
        return loss, float(self.all_sum(loss.detach().to(torch.float64)))

    def sum_gradients(self, model: nn.Module) -> None:
        """Every parameter's gradient summed over the ranks, in one flat buffer."""
        if not self.active:
            return
        params = [p for p in model.parameters() if p.requires_grad]
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params])
        dist.all_reduce(flat)
        k = 0
        for p in params:
            n = p.numel()
            p.grad.copy_(flat[k : k + n].view_as(p.grad))
            k += n

    def barrier(self) -> None:
        if self.active:
            dist.barrier()


def from_env(device: str = "cpu") -> Ranks:
    """The ranks ``torchrun`` started (``WORLD_SIZE`` > 1), joined into the
    default process group (gloo, or NCCL for a CUDA ``device``); one rank otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks()
    ranks = Ranks(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        backend = "nccl" if str(device).startswith("cuda") else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(ranks.local_rank)
        dist.init_process_group(backend)
    return ranks


def rank_device(device: str, ranks: Ranks) -> str:
    """A CUDA run's device for this rank (``cuda:LOCAL_RANK``); others as given."""
    return f"cuda:{ranks.local_rank}" if ranks.active and str(device).startswith("cuda") else device


def sample_rng(seed: int, step: int, position: int) -> np.random.Generator:
    """The generator of one position of one step's global batch (the same on every rank)."""
    return np.random.default_rng([seed, step, position])


class _SyncedStats(torch.autograd.Function):
    """Normalised features of (n, C) ``x`` with the batch's statistics over
    every rank; the backward all-reduces the two sums the gradient needs."""

    @staticmethod
    def forward(ctx, x, eps: float, ranks: Ranks):
        xd = x.double()
        stats = torch.cat([xd.sum(0), (xd * xd).sum(0), xd.new_tensor([x.shape[0]])])
        stats = ranks.all_sum(stats)
        c = x.shape[1]
        n = float(stats[-1])
        mean = stats[:c] / n
        var = (stats[c : 2 * c] / n - mean * mean).clamp_min(0.0)
        inv = torch.rsqrt(var + eps)
        xhat = ((xd - mean) * inv).to(x.dtype)
        ctx.save_for_backward(xhat, inv.to(x.dtype))
        ctx.n, ctx.ranks = n, ranks
        mean, unbiased = mean.to(x.dtype), (var * (n / max(n - 1.0, 1.0))).to(x.dtype)
        ctx.mark_non_differentiable(mean, unbiased)
        return xhat, mean, unbiased

    @staticmethod
    def backward(ctx, g, _gm, _gv):
        xhat, inv = ctx.saved_tensors
        sums = ctx.ranks.all_sum(torch.cat([g.double().sum(0), (g.double() * xhat.double()).sum(0)]))
        c = g.shape[1]
        mean_g = (sums[:c] / ctx.n).to(g.dtype)
        mean_gx = (sums[c:] / ctx.n).to(g.dtype)
        return (g - mean_g - xhat * mean_gx) * inv, None, None


def synced_batch_norm(
    x: torch.Tensor,
    weight: torch.Tensor | None,
    bias: torch.Tensor | None,
    running_mean: torch.Tensor | None,
    running_var: torch.Tensor | None,
    factor: float,
    eps: float,
    ranks: Ranks,
) -> torch.Tensor:
    """Training-mode batch norm of (n, C) ``x`` over every rank's rows (the
    running statistics updated with the global mean and unbiased variance)."""
    xhat, mean, var = _SyncedStats.apply(x, eps, ranks)
    with torch.no_grad():
        if running_mean is not None:
            running_mean.lerp_(mean.to(running_mean.dtype), factor)
        if running_var is not None:
            running_var.lerp_(var.to(running_var.dtype), factor)
    y = xhat
    if weight is not None:
        y = y * weight
    if bias is not None:
        y = y + bias
    return y


class SyncBatchNorm2d(nn.BatchNorm2d):
    """``nn.BatchNorm2d`` whose training statistics span every rank
    (:func:`synced_batch_norm`); its state dict is ``BatchNorm2d``'s."""

    ranks: Ranks = Ranks()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        factor = update_weight(self)
        b, c, h, w = x.shape
        flat = x.permute(0, 2, 3, 1).reshape(-1, c)
        y = synced_batch_norm(
            flat, self.weight, self.bias, self.running_mean, self.running_var, factor, self.eps, self.ranks
        )
        return y.view(b, h, w, c).permute(0, 3, 1, 2)


def convert_sync_batch_norm(model: nn.Module, ranks: Ranks) -> nn.Module:
    """``model`` with every batch norm synced across ``ranks`` (in place;
    parameters and state dicts unchanged): our sparse batch norm through its
    ``ranks``, ``nn.BatchNorm2d`` as :class:`SyncBatchNorm2d`."""
    from .sparse.modules import SparseBatchNorm

    if not ranks.active:
        return model
    for m in model.modules():
        if isinstance(m, SparseBatchNorm):
            m.ranks = ranks
        elif type(m) is nn.BatchNorm2d:
            m.__class__ = SyncBatchNorm2d
            m.ranks = ranks
    return model


__all__ = [
    "Ranks",
    "convert_sync_batch_norm",
    "from_env",
    "rank_device",
    "sample_rng",
    "synced_batch_norm",
]
