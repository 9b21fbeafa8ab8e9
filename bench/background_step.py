#!/usr/bin/env python3
"""The background model's training step at the co3d preset's size, per phase.

    python bench/background_step.py [--json] [--repeats N] [--threads N [N ...]]

One :class:`~perfception.radiance.train.background_step.BackgroundStep` on the
``co3d`` preset's multi-sphere image (16 layers of 512 x 1024 texels:
8.4M texels, 134 MB per float32 array) and its batch of 5,000 rays, from
random origins inside the object cube in random directions (a batch of the
fox capture draws pixels of every photo, so its rays point everywhere).
Per phase, the median of ``--repeats`` steps after 3 warm-up steps
(milliseconds): ``render`` (the forward), ``backward`` (``dL/dB`` into the
gradients), ``tv`` (svox2's TV on 1 % of the texels), ``update`` (RMSProp
on the touched texels, which also clears the gradients on the kernel).

Both paths run in the same process on the same rays, MSI and threads:
``kernel`` (sparse gradients kept between steps, the forward's samples kept
for the backward, atomic-free adds, the update over marked texels) and
``torch`` (the PyTorch path: autograd into fresh dense gradients, TV by
tensor ops, a masked update over a scan of the MSI), which is also what the
kernel path did before it kept sparse gradients. ``speedup`` is torch's
total over the kernel's.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _common import emit

from perfception.radiance.presets import preset
from perfception.radiance.render.background import Background
from perfception.radiance.train.background_step import BackgroundStep
from perfception.radiance.train.optim import RMSProp

PHASES = ("render", "backward", "tv", "update")


def phase_ms(backend: str, bg: Background, origins, dirs, repeats: int) -> dict:
    """Median milliseconds of each phase over ``repeats`` steps (3 warm-up)."""
    conf = preset("co3d").background
    step = BackgroundStep(backend)
    opt_c, opt_d = RMSProp(bg.color.reshape(-1, 3)), RMSProp(bg.density.reshape(-1))
    gen = torch.Generator().manual_seed(1)
    grad = torch.full((len(origins), 3), 1e-4)
    times = {p: [] for p in PHASES}
    for i in range(3 + repeats):
        t = [time.perf_counter()]
        step.render(bg, origins, dirs)
        t.append(time.perf_counter())
        step.backward(grad)
        t.append(time.perf_counter())
        step.add_tv(bg, conf.lambda_tv_color, conf.lambda_tv_density, conf.tv_fraction, gen)
        t.append(time.perf_counter())
        step.update(bg, opt_c, opt_d, lr_color=conf.lr_color(0), lr_density=conf.lr_density(0))
        t.append(time.perf_counter())
        if i >= 3:
            for k, p in enumerate(PHASES):
                times[p].append(1e3 * (t[k + 1] - t[k]))
    out = {p: statistics.median(v) for p, v in times.items()}
    out["total"] = sum(out.values())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--smoke", action="store_true", help="one measured step per backend and thread count, in seconds")
    args = ap.parse_args()
    if args.smoke:
        args.repeats = 1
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
        r = {}
        for backend in ("kernel", "torch"):
            bg = Background.empty(conf.background.layers, conf.background.resolution, conf.background.init_density)
            r[backend] = phase_ms(backend, bg, origins, dirs, args.repeats)
        r["speedup"] = r["torch"]["total"] / r["kernel"]["total"]
        result["threads"][str(threads)] = r
        for backend in ("kernel", "torch"):
            parts = ", ".join(f"{p} {r[backend][p]:.1f}" for p in PHASES)
            lines.append(f"  {threads} thread(s), {backend}: {r[backend]['total']:.1f} ms ({parts})")
        lines.append(f"  {threads} thread(s): the kernel's step is {r['speedup']:.2f}x the PyTorch path's")
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
