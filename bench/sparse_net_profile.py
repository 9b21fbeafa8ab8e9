#!/usr/bin/env python3
"""Where a Res16UNet34C forward + backward goes, on 1 and 2 threads.

    python bench/sparse_net_profile.py [--json] [--threads 1 2] [--repeats N]

The scene of ``bench/sparse_conv.py`` (about 110k surface voxels in 256^3),
32 input channels, 20 classes, one batch, as ``bench/sparse_conv.py``'s
network figure times it (a new batch each time: kernel maps are built inside).
Each thread count runs in its own child process. Reported per thread count:

* ``total_ms``: the median forward + backward;
* ``phases_ms``: the same step split by ``torch.profiler`` (self time of
  every operator, one profiled step after warm-up) into ``kernel_maps``
  (coordinate hashing, unique, searches, the neighbour tables), ``conv``
  (our fused convolution forward and backward, and the PyTorch path's
  matmuls and index_add where the kernel is off), ``norm_act`` (batch norm
  and ReLU, forward and backward), ``gather_scatter`` (index, index_add,
  cat, copies), ``alloc`` (empty / zeros / fill), ``other``;
* ``top_ops``: the 15 operators with the most self time.

Changes to the network are chosen by these shares and reported before and
after with this script.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys

from _common import REPO, emit

PHASES = (
    ("kernel_maps", r"unique|searchsorted|sort|neighbour_table|lookup|nonzero|bucketize|argsort|isin|pack"),
    ("conv", r"sparse_conv|conv_forward|conv_backward|SparseConvFunction|\bmm\b|addmm|matmul|bmm|linear"),
    ("norm_act", r"batch_norm|relu|threshold|native_batch_norm|NormAct"),
    ("gather_scatter", r"index|scatter|gather|cat|copy_|clone|contiguous|narrow|select|slice|stack"),
    ("alloc", r"empty|zeros|fill_|ones|full|resize_"),
)


def child(threads: int, repeats: int) -> dict:
    import numpy as np
    import torch
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(threads)
    sys.path.insert(0, str(REPO / "bench"))
    from sparse_conv import median_ms, scene_coords

    from perfception.learn.models import res16unet
    from perfception.learn.sparse import SparseTensor

    P = scene_coords()
    coords = torch.cat([torch.zeros(len(P), 1, dtype=torch.int32), torch.from_numpy(P).int()], 1)
    feats = torch.randn(len(P), 32, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    net = res16unet("Res16UNet34C", 32, 20)

    def step():
        net.zero_grad(set_to_none=True)
        net(SparseTensor.from_coords(coords, feats)).feats.sum().backward()

    total_ms = median_ms(step, repeats)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        step()
    rows = [(e.key, e.self_cpu_time_total / 1e3, e.count) for e in prof.key_averages()]
    profiled = sum(r[1] for r in rows)
    phases = dict.fromkeys([p for p, _ in PHASES] + ["other"], 0.0)
    for key, ms, _ in rows:
        name = next((p for p, rx in PHASES if re.search(rx, key)), "other")
        phases[name] += ms
    top = sorted(rows, key=lambda r: -r[1])[:15]
    return {
        "threads": threads,
        "voxels": int(len(P)),
        "total_ms": total_ms,
        "profiled_ms": profiled,
        "phases_ms": phases,
        "phases_share": {k: v / profiled for k, v in phases.items()} if profiled else {},
        "top_ops": [{"op": k, "self_ms": ms, "calls": n} for k, ms, n in top],
        "kernel": os.environ.get("PERFCEPTION_NO_KERNEL") != "1",
        "np": np.__version__,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.repeats)))
        return
    result, lines = {}, []
    for t in args.threads:
        env = {**os.environ, "OMP_NUM_THREADS": str(t)}
        proc = subprocess.run(
            [sys.executable, __file__, "--child", str(t), "--repeats", str(args.repeats)],
            capture_output=True,
            text=True,
            env=env,
        )
        if proc.returncode != 0:
            sys.exit(f"error: the {t}-thread child failed:\n{proc.stderr[-2000:]}")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        result[f"threads_{t}"] = r
        lines.append(
            f"{t} thread(s), {r['voxels']} voxels: Res16UNet34C forward + backward {r['total_ms']:.0f} ms (profiled "
            f"{r['profiled_ms']:.0f} ms)"
        )
        lines += [f"  {k:<15} {v:8.0f} ms  {100 * r['phases_share'][k]:5.1f} %" for k, v in r["phases_ms"].items()]
        lines += ["  top operators (self time):"] + [
            f"    {o['self_ms']:8.1f} ms  {o['calls']:5d}x  {o['op']}" for o in r["top_ops"]
        ]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
