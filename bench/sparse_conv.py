#!/usr/bin/env python3
"""Sparse convolution speed: our engine against spconv 2.3.8 and Open3D-ML.

    python bench/sparse_conv.py [--json] [--repeats N] [--threads N]

One scene of about 100k surface voxels on a 256^3 grid (planes and
spheres). For each engine, in its own child process (so peak memory is its
own): a 3x3x3 submanifold convolution 32 -> 32, forward with the kernel map
already built, forward + backward, and a Res16UNet34C forward + backward.
Each engine first runs alone in its own child process (its peak
memory, its correctness check, its times: medians of ``--repeats`` runs
after a warm-up, ``--unet-repeats`` network runs). Peak memory is the
child's peak resident set minus its resident set after setup (MB).

The ratios come from one more child, ``pair``: ours, ours on its PyTorch
path and spconv built in one process, taking turns for ``--rounds``
rounds (one more uncounted first); each ratio is taken within a round and
reported as the median over the rounds with its range (this VM's speed
drifts by tens of per cent between minutes, so ratios of runs made at
different times say little).

``ours`` is our engine with its fused C++ kernel (the CPU default),
``ours_torch`` the same engine on its PyTorch path (PERFCEPTION_NO_KERNEL=1).

Threads: ours and Open3D-ML use ``--threads`` (default: all cores); spconv
is timed with torch.set_num_threads(1), the only setting where its CPU build
is correct. The bench checks that claim every run: each engine's
submanifold convolution on the voxels of a 96^3 corner of the scene against
a dense float64 ``conv3d`` of the same weights, spconv at 1 and at 2
threads, ours at ``--threads``; the largest error is printed
(``*_max_error``). ``--threads 1`` gives the both-on-one-thread comparison.

``pair.roofline`` puts the network against the machine
(:func:`conv_roofline`, every round): its 3^3 and 2^3 convolutions'
arithmetic (``conv_gflop``), their GFLOP/s, its 1^3 convolutions'
(shortcuts and classifier: ``pointwise_gflop``), a 2048^2 float32 matrix
product's GFLOP/s on the same threads (a practical BLAS rate) and the
cores' FMA peak (a register-blocked loop, :func:`fma_gflop_per_s`), and
``floor_ms``, the network with every convolution at the sgemm rate.
``ratios.spconv_over_floor_unet34c_fwd_bwd`` is spconv's time over that
floor (the lead faster convolutions alone could give);
``ratios.spconv_over_arithmetic_unet34c_fwd_bwd`` and
``..._fma_peak_...`` spconv's time over every product of the network alone
at the sgemm rate and at the FMA peak. These are estimates of the most any
float32 engine computing these products could lead spconv by: they leave
out the network's other work (norms, gathers) and assume every product at
the rate of a dense loop.
spconv's CPU backward needs spconv.pytorch.ops.get_current_stream replaced
by a function returning 0 (done here). spconv is in the optional ``bench``
extra: ``PERFCEPTION_EXTRAS=test,bench scripts/setup.sh``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
from _common import peak_rss_mb
from _timing import spread

ENGINES = ("ours", "ours_torch", "spconv", "open3d")
# ours_torch: our engine with its C++ kernel switched off (the PyTorch path,
# what runs on CUDA or without a compiler), as the in-run baseline.
CHILD_ENV = {"ours_torch": {"PERFCEPTION_NO_KERNEL": "1"}}


def scene_coords(seed: int = 0) -> np.ndarray:
    """About 100k unique voxels (x, y, z) of planes and sphere shells in 256^3."""
    rng = np.random.default_rng(seed)
    R = 256
    g = np.arange(R)
    X, Y = np.meshgrid(g, g, indexing="ij")
    parts = [np.stack([X.ravel(), Y.ravel(), np.full(X.size, 10)], 1)]
    parts.append(np.stack([X.ravel()[:15000], np.full(15000, 30), Y.ravel()[:15000]], 1))
    for c, r in (((128, 128, 128), 40), ((60, 180, 100), 25)):
        n = int(40 * r * r)
        th, ph = rng.uniform(0, 2 * np.pi, n), np.arccos(rng.uniform(-1, 1, n))
        p = np.stack([c[0] + r * np.sin(ph) * np.cos(th), c[1] + r * np.sin(ph) * np.sin(th), c[2] + r * np.cos(ph)], 1)
        parts.append(np.floor(p).astype(np.int64))
    P = np.unique(np.concatenate(parts), axis=0)
    # --smoke: the 64^3 corner, a few thousand voxels (set for the child processes too)
    R = 64 if os.environ.get("PERFCEPTION_BENCH_SMOKE") else R
    return P[(P >= 0).all(1) & (P < R).all(1)]


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times)


def sgemm_gflop_per_s(n: int = 2048, repeats: int = 5) -> float:
    """The machine's practical float32 peak on torch's threads: a square
    n x n matrix product (BLAS), GFLOP/s of the median run."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / median_ms(lambda: a @ b, repeats) / 1e6


FMA_PEAK = None


def fma_gflop_per_s(threads: int, seconds: float = 0.5) -> float:
    """The cores' float32 peak, measured: ``bench/csrc/fma_peak.cpp``, a
    register-blocked loop of independent FMAs on the widest vectors
    (-march=native), one per thread; no memory traffic. NaN when it cannot
    be built."""
    global FMA_PEAK
    from pathlib import Path

    from perfception.extension import CppKernel

    if FMA_PEAK is None:
        source = Path(__file__).with_name("csrc") / "fma_peak.cpp"
        FMA_PEAK = CppKernel("perfception_bench_fma_peak", source, "FMA peak loop")
    mod = FMA_PEAK.load()
    if mod is None:
        return float("nan")
    rate = mod.fma_gflop_per_s(1_000_000, threads)  # about 1 ms: sizes the timed run
    iters = int(seconds * rate * 1e9 / (2 * 12 * mod.vector_width() * threads))
    return mod.fma_gflop_per_s(max(iters, 1_000_000), threads)


def conv_roofline(step, net=None) -> dict:
    """What the convolutions of one ``step()`` cost against the machine's rate.

    Runs ``step`` once with our convolution's forward and backward counted
    and timed: ``conv_gflop`` (2 C_in C_out per pair of the kernel map, for
    the forward product and for each gradient the backward computes),
    ``conv_ms`` and ``conv_gflop_per_s``; ``sgemm_gflop_per_s`` (see
    :func:`sgemm_gflop_per_s`); ``step_ms`` (that step); ``floor_ms``, that
    step with every convolution at the sgemm rate and everything else as it
    is; and ``arithmetic_ms``, the convolutions' arithmetic alone at that
    rate. ``pointwise_gflop``: the 1^3 convolutions of ``net`` (its
    shortcuts and classifier: plain matrix products, not through
    ``conv_forward``), forward and both gradients; ``all_products_ms``
    every product of the network at the sgemm rate. ``by_shape``: the
    convolutions per pass, kernel volume and channel counts.
    """
    from perfception.learn.sparse.functional import conv as conv_mod

    fwd, bwd = conv_mod.conv_forward, conv_mod.conv_backward
    shapes: dict = {}  # "pass K C_in->C_out" -> [GFLOP, ms, calls]

    def timed(fn, key, n, *a):
        t = time.perf_counter()
        out = fn(*a)
        row = shapes.setdefault(key, [0.0, 0.0, 0])
        row[0] += n / 1e9
        row[1] += (time.perf_counter() - t) * 1000
        row[2] += 1
        return out

    def key(kind, weight):
        return f"{kind} K={weight.shape[0]} {weight.shape[1]}->{weight.shape[2]}"

    def counted_fwd(feats, weight, kmap, backend="auto"):
        n = 2 * kmap.num_pairs * weight.shape[1] * weight.shape[2]
        return timed(fwd, key("forward", weight), n, feats, weight, kmap, backend)

    def counted_bwd(feats, weight, kmap, grad_out, need_input, need_weight, backend="auto"):
        n = 2 * kmap.num_pairs * weight.shape[1] * weight.shape[2] * (int(need_input) + int(need_weight))
        return timed(bwd, key("backward", weight), n, feats, weight, kmap, grad_out, need_input, need_weight, backend)

    pointwise = [0.0]  # GFLOP of the 1^3 convolutions (matrix products outside conv_forward)

    def count_pointwise(module, inputs, output):
        n = 2 * inputs[0].feats.shape[0] * module.in_channels * module.out_channels
        pointwise[0] += 3 * n / 1e9  # the forward, and the input's and the weight's gradients

    from perfception.learn.sparse.modules import SparseConv3d

    hooks = [
        m.register_forward_hook(count_pointwise)
        for m in (net.modules() if net is not None else ())
        if isinstance(m, SparseConv3d) and m.kernel_size == 1
    ]
    conv_mod.conv_forward, conv_mod.conv_backward = counted_fwd, counted_bwd
    try:
        t = time.perf_counter()
        step()
        step_ms = (time.perf_counter() - t) * 1000
    finally:
        conv_mod.conv_forward, conv_mod.conv_backward = fwd, bwd
        for h in hooks:
            h.remove()
    peak = sgemm_gflop_per_s()
    gflop, ms = sum(r[0] for r in shapes.values()), sum(r[1] for r in shapes.values())
    arithmetic_ms = gflop / peak * 1e3
    return {
        "conv_gflop": gflop,
        "pointwise_gflop": pointwise[0],
        "conv_ms": ms,
        "conv_gflop_per_s": gflop / ms * 1e3,
        "sgemm_gflop_per_s": peak,
        "step_ms": step_ms,
        "arithmetic_ms": arithmetic_ms,
        "all_products_ms": (gflop + pointwise[0]) / peak * 1e3,
        "floor_ms": step_ms - ms + arithmetic_ms,
        "by_shape": {
            k: {"gflop": g, "ms": t, "calls": c, "gflop_per_s": g / t * 1e3}
            for k, (g, t, c) in sorted(shapes.items(), key=lambda kv: -kv[1][1])
        },
    }


CHECK_SIZE = 96


def dense_reference(P: np.ndarray, feats, weight_oikkk):
    """A submanifold 3^3 convolution at the voxels ``P`` of the CHECK_SIZE^3
    corner, computed densely in float64 with ``conv3d`` (weights (out, in, 3, 3, 3))."""
    import torch
    import torch.nn.functional as F

    s = CHECK_SIZE
    pt = torch.from_numpy(P).long()
    dense = torch.zeros(1, feats.shape[1], s, s, s, dtype=torch.float64)
    dense[0, :, pt[:, 0], pt[:, 1], pt[:, 2]] = feats.double().t()
    return F.conv3d(dense, weight_oikkk.double(), padding=1)[0, :, pt[:, 0], pt[:, 1], pt[:, 2]].t()


def check_corner(P: np.ndarray) -> np.ndarray:
    return P[(P < CHECK_SIZE).all(1)]


def timings(fwd, fwd_bwd, unet, repeats: int, unet_repeats: int) -> dict:
    """An engine's result: median times of the conv forward, forward+backward
    and (where it has one, else None) the Res16UNet34C forward+backward."""
    import torch

    return {
        "conv_fwd_ms": median_ms(fwd, repeats),
        "conv_fwd_bwd_ms": median_ms(fwd_bwd, repeats),
        "unet34c_fwd_bwd_ms": None if unet is None else median_ms(unet, unet_repeats),
        "threads": torch.get_num_threads(),
    }


def failed(error: str) -> dict:
    """The result of an engine that could not run."""
    return {"error": error, "conv_fwd_ms": None, "conv_fwd_bwd_ms": None, "unet34c_fwd_bwd_ms": None, "peak_mb": None}


@dataclass
class Sides:
    """One engine's three timed workloads on the scene (each a callable doing
    one run), its convolution module and (ours) its network."""

    fwd: object
    fwd_bwd: object
    unet: object
    conv: object = None
    net: object = None


def ours_sides(P, backend: str = "auto") -> Sides:
    """Our engine on ``backend`` ("auto": the kernel; "torch": the PyTorch path)."""
    import torch

    from perfception.learn.models import res16unet
    from perfception.learn.sparse import SparseConv3d, SparseTensor
    from perfception.learn.sparse.backend import use_backend

    coords = torch.cat([torch.zeros(len(P), 1, dtype=torch.int32), torch.from_numpy(P).int()], 1)
    feats = torch.randn(len(P), 32)
    conv = SparseConv3d(32, 32, 3, backend=backend)
    x = SparseTensor.from_coords(coords, feats)
    conv(x)  # builds and caches the kernel map

    def fwd():
        with torch.no_grad():
            conv(x)

    def fwd_bwd():
        f = feats.clone().requires_grad_(True)
        conv(x.replace(f)).feats.sum().backward()

    net = use_backend(res16unet("Res16UNet34C", 32, 20), backend)

    def unet():
        xx = SparseTensor.from_coords(coords, feats)  # a new batch: maps are built inside
        net(xx).feats.sum().backward()

    return Sides(fwd, fwd_bwd, unet, conv, net)


def run_ours(P, repeats, unet_repeats):
    import torch

    from perfception.learn.sparse import SparseTensor
    from perfception.learn.sparse._kernel import load_kernel

    if load_kernel() is None and "PERFCEPTION_NO_KERNEL" not in os.environ:
        raise RuntimeError("the C++ sparse-conv kernel did not build; see the warning above")
    sides = ours_sides(P)
    base = peak_rss_mb()
    res = timings(sides.fwd, sides.fwd_bwd, sides.unet, repeats, unet_repeats)
    res["peak_mb"] = peak_rss_mb() - base  # before the check's dense conv3d
    conv = sides.conv
    C = check_corner(P)
    cc = torch.cat([torch.zeros(len(C), 1, dtype=torch.int32), torch.from_numpy(C).int()], 1)
    cf = torch.randn(len(C), 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        got = conv(SparseTensor.from_coords(cc, cf))
    # Our weight is (27, in, out) over offsets in x-major order: to conv3d's (out, in, 3, 3, 3).
    w = conv.weight.detach().view(3, 3, 3, 32, 32).permute(4, 3, 0, 1, 2)
    order = _rows_of(got.C[:, 1:].numpy(), C)
    res[f"max_error_{torch.get_num_threads()}_threads"] = float(
        (got.feats.double()[order] - dense_reference(C, cf, w)).abs().max()
    )
    return res, base


def _rows_of(coords: np.ndarray, P: np.ndarray) -> np.ndarray:
    """For each row of ``P``, its row in ``coords`` (the same voxel set)."""
    key = lambda a: (a[:, 0].astype(np.int64) * 1024 + a[:, 1]) * 1024 + a[:, 2]
    kc = key(coords)
    order = np.argsort(kc)
    return order[np.searchsorted(kc[order], key(P))]


def spconv_sides(P) -> Sides:
    """spconv 2.3.8's workloads (run them at one thread: see the module docstring)."""
    import spconv.pytorch as spconv
    import spconv.pytorch.ops as ops
    import torch

    ops.get_current_stream = lambda: 0
    from _spconv_unet import SpconvRes16UNet34C

    idx = torch.cat([torch.zeros(len(P), 1, dtype=torch.int32), torch.from_numpy(P).int()], 1)
    feats = torch.randn(len(P), 32)
    conv = spconv.SubMConv3d(32, 32, 3, bias=False, indice_key="subm1")
    x = spconv.SparseConvTensor(feats, idx, [256, 256, 256], 1)
    y = conv(x)  # builds the indice pairs, cached in y.indice_dict

    def with_cached(f):
        t = x.replace_feature(f)
        t.indice_dict = y.indice_dict
        return conv(t)

    def fwd():
        with torch.no_grad():
            with_cached(feats)

    def fwd_bwd():
        with_cached(feats.clone().requires_grad_(True)).features.sum().backward()

    net = SpconvRes16UNet34C(32, 20)

    def unet():
        net(spconv.SparseConvTensor(feats, idx, [256, 256, 256], 1)).features.sum().backward()

    return Sides(fwd, fwd_bwd, unet, conv)


def run_spconv(P, repeats, unet_repeats):
    import torch

    torch.set_num_threads(1)
    import spconv.pytorch as spconv

    sides = spconv_sides(P)
    base = peak_rss_mb()
    fwd, fwd_bwd, unet = sides.fwd, sides.fwd_bwd, sides.unet
    res = timings(fwd, fwd_bwd, unet, repeats, unet_repeats)
    res["peak_mb"] = peak_rss_mb() - base  # before the check's dense conv3d
    # The claim that spconv's CPU build is only correct on one thread, checked.
    C = check_corner(P)
    cidx = torch.cat([torch.zeros(len(C), 1, dtype=torch.int32), torch.from_numpy(C).int()], 1)
    cf = torch.randn(len(C), 32, generator=torch.Generator().manual_seed(1))
    check = spconv.SubMConv3d(32, 32, 3, bias=False)
    ref = dense_reference(C, cf, check.weight.detach().permute(0, 4, 1, 2, 3))  # spconv: (out, 3, 3, 3, in)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with torch.no_grad():
            out = check(spconv.SparseConvTensor(cf, cidx, [CHECK_SIZE] * 3, 1))
        order = _rows_of(out.indices[:, 1:].numpy(), C)
        res[f"max_error_{threads}_threads"] = float((out.features.double()[order] - ref).abs().max())
    torch.set_num_threads(1)
    res["reference_max_abs"] = float(ref.abs().max())
    return res, base


def run_open3d(P, repeats, unet_repeats):
    import open3d.ml.torch as ml3d
    import torch

    pos = torch.from_numpy(P).float() + 0.5
    feats = torch.randn(len(P), 32)
    conv = ml3d.layers.SparseConv(in_channels=32, filters=32, kernel_size=[3, 3, 3], use_bias=False)
    conv(feats, pos, pos, 1.0)  # neighbour search done once; reuse it below
    values = dict(conv._conv_values)
    base = peak_rss_mb()

    def call(f):
        return ml3d.ops.continuous_conv(**{**values, "inp_features": f, "filters": conv.kernel})

    def fwd():
        with torch.no_grad():
            call(feats)

    def fwd_bwd():
        call(feats.clone().requires_grad_(True)).sum().backward()

    # Open3D-ML has no Res16UNet; not comparable layer for layer.
    return timings(fwd, fwd_bwd, None, repeats, unet_repeats), base


KINDS = ("conv_fwd", "conv_fwd_bwd", "unet34c_fwd_bwd")


def run_pair(P, repeats: int, rounds: int, threads: int) -> dict:
    """Our kernel, our PyTorch path and spconv in one process, taking turns.

    Each of ``rounds`` rounds (after one uncounted) times every engine's
    convolution forward and forward + backward (medians of ``repeats``) and
    one Res16UNet34C forward + backward each, ours under
    :func:`conv_roofline`, then the sgemm and FMA rates. Ratios are taken
    within each round; the result gives their median and range, so a drift
    of the machine's speed lands on both sides of each ratio alike."""
    import torch

    engines = {"ours": ours_sides(P), "ours_torch": ours_sides(P, "torch")}
    try:
        engines["spconv"] = spconv_sides(P)
    except ImportError:
        pass
    engine_threads = {"ours": threads, "ours_torch": threads, "spconv": 1}
    per_round = []
    for r in range(1 + rounds):
        row: dict = {e: {} for e in engines}
        for e, sides in engines.items():
            torch.set_num_threads(engine_threads[e])
            row[e]["conv_fwd"] = median_ms(sides.fwd, repeats)
            row[e]["conv_fwd_bwd"] = median_ms(sides.fwd_bwd, repeats)
            if e == "ours":
                roof = conv_roofline(sides.unet, sides.net)
                row[e]["unet34c_fwd_bwd"] = roof["step_ms"]
            else:
                t = time.perf_counter()
                sides.unet()
                row[e]["unet34c_fwd_bwd"] = (time.perf_counter() - t) * 1000
        torch.set_num_threads(threads)
        roof["fma_gflop_per_s"] = fma_gflop_per_s(threads)
        roof["fma_ms"] = (roof["conv_gflop"] + roof["pointwise_gflop"]) / roof["fma_gflop_per_s"] * 1e3
        row["roofline"] = roof
        if r:  # the first round warms caches, allocators and spconv's tuner
            per_round.append(row)
    ratios = {}
    for e in engines:
        for k in KINDS if e != "ours" else ():
            ratios[f"{e}_over_ours_{k}"] = spread([x[e][k] / x["ours"][k] for x in per_round])
    if "spconv" in engines:
        theirs = [x["spconv"]["unet34c_fwd_bwd"] for x in per_round]
        roofs = [x["roofline"] for x in per_round]
        # The most our network could gain on spconv's at these threads: every
        # convolution at the sgemm rate, then every product at the sgemm rate
        # and at the FMA peak (estimates: the products alone, nothing else).
        for name, key in (("floor", "floor_ms"), ("arithmetic", "all_products_ms"), ("fma_peak", "fma_ms")):
            ratios[f"spconv_over_{name}_unet34c_fwd_bwd"] = spread([t / q[key] for t, q in zip(theirs, roofs)])
    rates = ("conv_gflop_per_s", "sgemm_gflop_per_s", "fma_gflop_per_s", "floor_ms", "all_products_ms", "fma_ms")
    last = per_round[-1]["roofline"]
    return {
        "rounds": rounds,
        "threads": {e: engine_threads[e] for e in engines},
        "times_ms": {e: {k: spread([x[e][k] for x in per_round]) for k in KINDS} for e in engines},
        "ratios": ratios,
        "roofline": {
            "conv_gflop": last["conv_gflop"],
            "pointwise_gflop": last["pointwise_gflop"],
            **{k: spread([x["roofline"][k] for x in per_round]) for k in rates},
            "by_shape": last["by_shape"],
        },
    }


def child(engine: str, repeats: int, unet_repeats: int, threads: int, rounds: int = 5) -> None:
    import torch

    torch.set_num_threads(threads)
    P = scene_coords()
    if engine == "pair":
        print(json.dumps(run_pair(P, repeats, rounds, threads)))
        return
    try:
        fn = {"ours": run_ours, "ours_torch": run_ours, "spconv": run_spconv, "open3d": run_open3d}[engine]
        res, base = fn(P, repeats, unet_repeats)
        res.setdefault("peak_mb", peak_rss_mb() - base)
        res["voxels"] = int(len(P))
    except ImportError as e:
        res = failed(f"{engine} is not installed ({e})")
    print(json.dumps(res))


def _x(v: dict, fmt: str = "{:.2f}") -> str:
    return f"{fmt.format(v['median'])} ({fmt.format(v['range'][0])}-{fmt.format(v['range'][1])})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeats", type=int, default=7, help="runs of each convolution per median")
    ap.add_argument("--unet-repeats", type=int, default=1, help="network runs in each engine's own process")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the engines in one process")
    ap.add_argument(
        "--threads", type=int, default=os.cpu_count(), help="threads for ours and Open3D-ML (spconv is timed on 1)"
    )
    ap.add_argument("--smoke", action="store_true", help="a 64^3 corner of the scene, one round: seconds")
    ap.add_argument("--engine", choices=(*ENGINES, "pair"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.smoke:
        os.environ["PERFCEPTION_BENCH_SMOKE"] = "1"
        args.repeats, args.rounds = 1, 1
    if args.engine:
        child(args.engine, args.repeats, args.unet_repeats, args.threads, args.rounds)
        return
    results = {}
    for e in (*ENGINES, "pair"):
        cmd = [sys.executable, __file__, "--engine", e, "--repeats", str(args.repeats)]
        cmd += ["--unet-repeats", str(args.unet_repeats), "--threads", str(args.threads), "--rounds", str(args.rounds)]
        env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), **CHILD_ENV.get(e, {})}
        out = subprocess.run(cmd, capture_output=True, text=True, env=env)
        lines = [l for l in out.stdout.splitlines() if l.startswith("{")]
        results[e] = json.loads(lines[-1]) if lines else failed(out.stderr.strip()[-500:])
    pair = results["pair"]
    if "error" in pair:
        raise SystemExit(f"the interleaved run failed: {pair['error']}")
    results["ratios"] = pair["ratios"]
    if args.json:
        print(json.dumps(results, indent=1))
        return
    ours = results["ours"]
    print(f"{ours.get('voxels', '?')} voxels, 3x3x3 submanifold conv 32->32 (kernel map cached), Res16UNet34C fwd+bwd")
    print(f"each engine in its own process (medians of {args.repeats}; {args.unet_repeats} network runs):")
    print(f"{'engine':10} {'threads':>7} {'fwd ms':>9} {'fwd+bwd ms':>11} {'UNet34C ms':>11} {'peak MB':>8}")
    for e in ENGINES:
        r = results[e]
        if "error" in r:
            print(f"{e:10} unavailable: {r['error'][:120]}")
            continue
        fmt = lambda v: f"{v:.1f}" if v is not None else "n/a"
        print(
            f"{e:10} {r['threads']:>7} {fmt(r['conv_fwd_ms']):>9} {fmt(r['conv_fwd_bwd_ms']):>11} "
            f"{fmt(r['unet34c_fwd_bwd_ms']):>11} {fmt(r['peak_mb']):>8}"
        )
    print(f"interleaved in one process, {pair['rounds']} rounds (median, range), ms:")
    for e, t in pair["times_ms"].items():
        print(f"  {e:10} " + "   ".join(f"{k} {_x(v, '{:.0f}')}" for k, v in t.items()))
    for k, v in pair["ratios"].items():
        print(f"  {k}: {_x(v)}x")
    roof = pair["roofline"]
    print(
        f"  ours, Res16UNet34C: {roof['conv_gflop']:.0f} GFLOP of 3^3 / 2^3 convolution and "
        f"{roof['pointwise_gflop']:.1f} GFLOP of 1^3 ones, convolutions at {_x(roof['conv_gflop_per_s'], '{:.0f}')} "
        f"GFLOP/s; sgemm {_x(roof['sgemm_gflop_per_s'], '{:.0f}')} GFLOP/s, FMA peak "
        f"{_x(roof['fma_gflop_per_s'], '{:.0f}')} GFLOP/s"
    )
    for k, r in roof["by_shape"].items():
        print(
            f"    {k:28} {r['ms']:7.0f} ms  {r['gflop']:6.1f} GFLOP  {r['gflop_per_s']:5.0f} GFLOP/s  "
            f"({r['calls']} calls)"
        )
    for e in ENGINES:
        errs = {k: v for k, v in results[e].items() if k.startswith("max_error")}
        if errs:
            ref = results[e].get("reference_max_abs")
            print(
                f"  {e} against a dense float64 conv3d (96^3 corner): "
                + ", ".join(f"{k[10:].replace('_', ' ')} {v:.2e}" for k, v in errs.items())
                + (f" (values up to {ref:.2f})" if ref else "")
            )


if __name__ == "__main__":
    main()
