#!/usr/bin/env python3
"""The background model's training step at the co3d preset's size, per phase.

    python bench/background_step.py [--json] [--repeats N] [--threads N [N ...]]

One :class:`~perfception.radiance.train.background_step.BackgroundStep` on the
``co3d`` preset's multi-sphere image (16 layers of 512 x 1024 texels:
8.4M texels, 134 MB per float32 array) and its batch of 5,000 rays, from
random origins inside the object cube in random directions (a batch of the
fox capture draws pixels of every photo, so its rays point everywhere).
The two paths take turns, step by step; per phase, the median of
``--repeats`` steps after 3 warm-up steps (milliseconds): ``render`` (the forward), ``backward`` (``dL/dB`` into the
gradients), ``tv`` (svox2's TV on 1 % of the texels), ``update`` (RMSProp
on the touched texels, which also clears the gradients on the kernel).

Both paths run in the same process on the same rays, MSI and threads:
``kernel`` (sparse gradients kept between steps, the forward's samples kept
for the backward, atomic-free adds, the update over marked texels) and
``torch`` (the PyTorch path: autograd into fresh dense gradients, TV by
tensor ops, a masked update over a scan of the MSI), which is also what the
kernel path did before it kept sparse gradients. ``speedup`` is torch's
step over the kernel's next to it, the median over the steps with its range.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _common import emit
from _timing import spread

from perfception.radiance.presets import preset
from perfception.radiance.render.background import Background
from perfception.radiance.train.background_step import BackgroundStep
from perfception.radiance.train.optim import RMSProp

PHASES = ("render", "backward", "tv", "update")


class Stepper:
    """One backend's training steps on its own MSI and optimisers, phase by phase."""

    def __init__(self, backend: str, layers: int, rows: int, init_density: float, origins, dirs):
        self.conf = preset("co3d").background
        self.step = BackgroundStep(backend)
        self.bg = Background.empty(layers, rows, init_density)
        self.opt_c, self.opt_d = RMSProp(self.bg.color.reshape(-1, 3)), RMSProp(self.bg.density.reshape(-1))
        self.gen = torch.Generator().manual_seed(1)
        self.origins, self.dirs = origins, dirs
        self.grad = torch.full((len(origins), 3), 1e-4)

    def once(self) -> dict:
        """One step: milliseconds of each phase."""
        conf, bg = self.conf, self.bg
        t = [time.perf_counter()]
        self.step.render(bg, self.origins, self.dirs)
        t.append(time.perf_counter())
        self.step.backward(self.grad)
        t.append(time.perf_counter())
        self.step.add_tv(bg, conf.lambda_tv_color, conf.lambda_tv_density, conf.tv_fraction, self.gen)
        t.append(time.perf_counter())
        self.step.update(bg, self.opt_c, self.opt_d, lr_color=conf.lr_color(0), lr_density=conf.lr_density(0))
        t.append(time.perf_counter())
        return {p: 1e3 * (t[k + 1] - t[k]) for k, p in enumerate(PHASES)}


def interleaved_steps(steppers: dict, repeats: int, warmup: int = 3) -> dict:
    """Each backend's step in turn, ``warmup`` + ``repeats`` times: per
    backend the median of each phase and of the step's total (ms) over the
    counted steps, and ``speedup``, torch's total over the kernel's step by
    step (median and range)."""
    steps: dict = {name: [] for name in steppers}
    for i in range(warmup + repeats):
        for name, s in steppers.items():
            row = s.once()
            if i >= warmup:
                steps[name].append(row)
    out: dict = {}
    for name, rows in steps.items():
        out[name] = {p: statistics.median(r[p] for r in rows) for p in PHASES}
        out[name]["total"] = statistics.median(sum(r.values()) for r in rows)
    out["speedup"] = spread(
        [sum(t.values()) / sum(k.values()) for t, k in zip(steps["torch"], steps["kernel"], strict=True)]
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--smoke", action="store_true", help="one measured step per backend and thread count, in seconds")
    args = ap.parse_args()
    if args.smoke:
        args.repeats = 2
    conf = preset("co3d")
    g = torch.Generator().manual_seed(0)
    n = conf.optim.batch_size
    origins = (torch.rand(n, 3, generator=g) - 0.5) * 1.0
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    result = {"layers": conf.background.layers, "rows": conf.background.resolution, "rays": n, "threads": {}}
    lines = [
        f"background step, {conf.background.layers} x {conf.background.resolution} x {2 * conf.background.resolution} "
        f"MSI, {n} rays:"
    ]
    for threads in args.threads:
        torch.set_num_threads(threads)
        size = (conf.background.layers, conf.background.resolution, conf.background.init_density)
        r = interleaved_steps({b: Stepper(b, *size, origins, dirs) for b in ("kernel", "torch")}, args.repeats)
        result["threads"][str(threads)] = r
        for backend in ("kernel", "torch"):
            parts = ", ".join(f"{p} {r[backend][p]:.1f}" for p in PHASES)
            lines.append(f"  {threads} thread(s), {backend}: {r[backend]['total']:.1f} ms ({parts})")
        sp = r["speedup"]
        lines.append(
            f"  {threads} thread(s): the kernel's step is {sp['median']:.2f}x the PyTorch path's "
            f"({sp['range'][0]:.2f}-{sp['range'][1]:.2f} over {args.repeats} steps)"
        )
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
