#!/usr/bin/env python3
"""The results page: runs the benchmarks (or reads what they last wrote)
and writes ``docs/results.md`` and the README's results table.

    python bench/report.py [--run NAME ...] [--run-all] [--list]

``--run`` runs the named benchmarks (``--run-all``: every one; ``--list``
names them) with ``--json`` in a child process each and keeps each result,
with the commit (and whether the tree had uncommitted changes), the date,
the CPU model, the thread count and the seconds it took, in
``docs/results/NAME.json``. Then, always, ``docs/results.md`` is written
from every result kept there (each table says which commit and machine its
figures come from), and the table between the README's
``<!-- results:begin -->`` and ``<!-- results:end -->`` markers is
rewritten from the same figures. No figure is typed by hand.

Each record also keeps the hash of every repository file its run used (the
modules its processes loaded, the C++ sources of the kernels they built, the
bench script: :mod:`perfception._code_log`); a record whose files differ in
the tree now is marked stale, naming them, on the page and in the README's
``code`` column, until it is run again.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs" / "results"
PAGE = REPO / "docs" / "results.md"
README = REPO / "README.md"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


@dataclass(frozen=True)
class Figure:
    """One figure of a result: a label, the key path into its JSON, a unit,
    a format, and whether it goes in the README's table too."""

    label: str
    path: str
    unit: str = ""
    fmt: str = "{:.2f}"
    readme: bool = False
    #: where a figure's range lies when the bench keeps it beside the median (``[lo, hi]``)
    range_path: str = ""

    def text(self, result: dict) -> str | None:
        """This figure of a bench's ``result``, formatted, with its range where it has one."""
        value = lookup(result, self.path)
        if self.range_path and isinstance(value, (int, float)):
            value = {"median": value, "range": lookup(result, self.range_path)}
        return formatted(self, value)


@dataclass(frozen=True)
class Bench:
    script: str
    what: str
    args: tuple = ()
    figures: tuple = field(default_factory=tuple)


def _recipe_figures(case: str, what: str) -> tuple:
    """The figures of one case of ``bench/paper_recipe.py``."""
    return (
        Figure(f"{what} in full: PSNR", f"{case}.psnr_mean", "dB", readme=True),
        Figure(f"{what}: LPIPS-VGG", f"{case}.lpips_mean", "", "{:.3f}", readme=True),
        Figure(f"{what}: training seconds", f"{case}.train_seconds", "s", "{:.0f}", readme=True),
        Figure(f"{what}: peak memory", f"{case}.peak_rss_gb", "GiB"),
        Figure(f"{what}: step the probe view converged (within 0.1 dB)", f"{case}.converged_step", "", "{:d}"),
    )


BENCHES = {
    "fit_quality": Bench(
        "fit_quality.py",
        "held-out PSNR of fits of the real samples (kitchen RGB-D, lego) and of generated objects in an environment, "
        "with and without the background model",
        figures=(
            Figure("kitchen (320x240, 128^3, 6,000 steps) PSNR", "kitchen.psnr_mean", "dB", readme=True),
            Figure("kitchen SSIM", "kitchen.ssim_mean", "", "{:.3f}"),
            Figure("kitchen seconds", "kitchen.seconds", "s", "{:.0f}", readme=True),
            Figure(
                "lego (200x200, 128^3, 2,000 steps) PSNR on held-out training views (the sample has no test split)",
                "lego.psnr_mean",
                "dB",
                readme=True,
            ),
            Figure("lego seconds", "lego.seconds", "s", "{:.0f}", readme=True),
            Figure("object with the background model PSNR", "object.psnr_background", "dB", readme=True),
            Figure("object with a constant background PSNR", "object.psnr_constant", "dB", readme=True),
            Figure("lego in an environment, background model PSNR", "lego_env.psnr_background", "dB"),
            Figure("lego in an environment, constant background PSNR", "lego_env.psnr_constant", "dB"),
            Figure("kitchen LPIPS-VGG", "kitchen.lpips_mean", "", "{:.3f}", readme=True),
            Figure("lego LPIPS-VGG", "lego.lpips_mean", "", "{:.3f}", readme=True),
            Figure("fox (1080x1920 photos, object-quick) PSNR", "fox.psnr_mean", "dB", readme=True),
            Figure("fox LPIPS-VGG", "fox.lpips_mean", "", "{:.3f}"),
            Figure("fox seconds end to end", "fox.seconds", "s", "{:.0f}", readme=True),
            Figure("fox peak memory", "fox.peak_rss_gib", "GiB"),
        ),
    ),
    "fit_quality_full": Bench(
        "fit_quality.py",
        "held-out PSNR at the sizes users fit: the kitchen at 640x480 (its camera-alignment schedule chosen on a "
        "validation split, then the test views scored once) and the lego at 400x400",
        args=("--full", "--select-align"),
        figures=(
            Figure("kitchen 640x480, recorded test poses: PSNR", "kitchen_full.psnr_mean", "dB", readme=True),
            Figure(
                "kitchen, test poses moved by the interpolated training corrections: PSNR",
                "kitchen_full.interpolated_psnr_mean",
                "dB",
                readme=True,
            ),
            Figure("kitchen, test cameras aligned (BARF's protocol): PSNR", "kitchen_full.aligned_psnr_mean", "dB"),
            Figure("kitchen LPIPS-VGG", "kitchen_full.lpips_mean", "", "{:.3f}"),
            Figure(
                "kitchen alignment schedule chosen on validation (% of the steps)",
                "kitchen_full.chosen_align_percent",
                "",
                "{}",
            ),
            Figure("kitchen seconds end to end (the chosen fit)", "kitchen_full.seconds", "s", "{:.0f}", readme=True),
            Figure(
                "lego 400x400 PSNR (held-out training views; Plenoxels' 34.1 dB is 800x800 on the test split)",
                "lego_full.psnr_mean",
                "dB",
                readme=True,
            ),
            Figure("lego LPIPS-VGG", "lego_full.lpips_mean", "", "{:.3f}"),
            Figure("lego seconds end to end", "lego_full.seconds", "s", "{:.0f}", readme=True),
        ),
    ),
    "fit_throughput": Bench(
        "fit_throughput.py",
        "training-step throughput of the fused kernel against a naive dense PyTorch Plenoxel (same rays, same threads)",
        figures=(
            Figure("kernel step", "step_ms.kernel", "ms", "{:.1f}"),
            Figure("naive dense step", "step_ms.naive", "ms", "{:.1f}"),
            Figure("rays per second (kernel)", "rays_per_s", "", "{:,.0f}"),
            Figure(
                "kernel speed-up over the PyTorch path (same sparse grid and skipping)",
                "torch_path_ratio",
                "x",
                "{:.1f}",
                readme=True,
            ),
            Figure("kernel speed-up over a naive dense grid_sample step", "ratio", "x", "{:.1f}", readme=True),
        ),
    ),
    "init_from_depth": Bench(
        "init_from_depth.py",
        "the depth-init stage against Open3D's VoxelBlockGrid TSDF on the kitchen's 100 frames at 640x480",
        figures=(
            Figure("TSDF time / init time, end to end", "ratio", "x", readme=True),
            Figure("TSDF time / init time, like for like (every pixel)", "like_for_like.ratio", "x", readme=True),
            Figure(
                "TSDF time / init time, like for like at the stage's budget",
                "like_for_like_strided.ratio",
                "x",
                readme=True,
            ),
        ),
    ),
    "sparse_conv": Bench(
        "sparse_conv.py",
        "our sparse convolution against spconv 2.3.8 and Open3D-ML, every engine on one thread (spconv's CPU build is "
        "only correct there; needs the bench extra); ratios and rates from 5 rounds of the engines taking turns in one "
        "process (median, range)",
        args=("--threads", "1"),
        figures=(
            Figure("spconv / ours, conv forward (1 thread each)", "ratios.spconv_over_ours_conv_fwd", "x", readme=True),
            Figure("spconv / ours, conv forward + backward", "ratios.spconv_over_ours_conv_fwd_bwd", "x"),
            Figure(
                "spconv / ours, Res16UNet34C forward + backward (1 thread each)",
                "ratios.spconv_over_ours_unet34c_fwd_bwd",
                "x",
                readme=True,
            ),
            Figure("ours, Res16UNet34C forward + backward", "pair.times_ms.ours.unet34c_fwd_bwd", "ms", "{:.0f}"),
            Figure("spconv, Res16UNet34C forward + backward", "pair.times_ms.spconv.unet34c_fwd_bwd", "ms", "{:.0f}"),
            Figure("our PyTorch path / our kernel, Res16UNet34C", "ratios.ours_torch_over_ours_unet34c_fwd_bwd", "x"),
            Figure(
                "Res16UNet34C's 3^3 and 2^3 convolutions, forward + backward",
                "pair.roofline.conv_gflop",
                "GFLOP",
                "{:.0f}",
            ),
            Figure("its 1^3 convolutions (shortcuts, classifier)", "pair.roofline.pointwise_gflop", "GFLOP", "{:.1f}"),
            Figure("our convolutions' rate", "pair.roofline.conv_gflop_per_s", "GFLOP/s", "{:.0f}"),
            Figure(
                "a float32 sgemm's rate (2048^2, same thread)", "pair.roofline.sgemm_gflop_per_s", "GFLOP/s", "{:.0f}"
            ),
            Figure(
                "the core's FMA peak (register-blocked loop, same thread)",
                "pair.roofline.fma_gflop_per_s",
                "GFLOP/s",
                "{:.0f}",
            ),
            Figure("ours with every convolution at the sgemm rate", "pair.roofline.floor_ms", "ms", "{:.0f}"),
            Figure("spconv / that floor (1 thread each)", "ratios.spconv_over_floor_unet34c_fwd_bwd", "x", readme=True),
            Figure(
                "spconv / every product of the network at the sgemm rate (an estimate of the most any float32 engine "
                "could lead by)",
                "ratios.spconv_over_arithmetic_unet34c_fwd_bwd",
                "x",
                readme=True,
            ),
            Figure(
                "spconv / every product at the FMA peak (the same estimate against the core's peak)",
                "ratios.spconv_over_fma_peak_unet34c_fwd_bwd",
                "x",
                readme=True,
            ),
            Figure(
                "spconv's largest error at 2 threads (dense float64 reference)",
                "spconv.max_error_2_threads",
                "",
                "{:.2f}",
            ),
        ),
    ),
    "sparse_net_profile": Bench(
        "sparse_net_profile.py",
        "where a Res16UNet34C forward + backward goes, on 1 and 2 threads",
        args=("--threads", "1", "2"),
        figures=(
            Figure("Res16UNet34C forward + backward, 1 thread", "threads_1.total_ms", "ms", "{:.0f}"),
            Figure("Res16UNet34C forward + backward, 2 threads", "threads_2.total_ms", "ms", "{:.0f}", readme=True),
            Figure("convolution share, 1 thread", "threads_1.phases_share.conv", "", "{:.2f}"),
        ),
    ),
    "segment_step": Bench(
        "segment_step.py",
        "seconds per segmentation training iteration (Res16UNet34C) on a ScanNet-sized room of 110k voxels",
        args=("--threads", "1", "2"),
        figures=(
            Figure(
                "training iteration, 1 thread",
                "threads_1.s_per_iteration",
                "s",
                readme=True,
                range_path="threads_1.s_range",
            ),
            Figure(
                "training iteration, 2 threads",
                "threads_2.s_per_iteration",
                "s",
                readme=True,
                range_path="threads_2.s_range",
            ),
            Figure(
                "freed memory returned to the system / kept, 1 thread (total time of the same steps)",
                "threads_1.freed_memory_returned_over_kept",
                "x",
            ),
            Figure("page faults per iteration, kept, 1 thread", "threads_1.minor_faults_per_iteration", "", "{:,.0f}"),
            Figure(
                "page faults per iteration, returned, 1 thread",
                "threads_1.freed_memory_returned.minor_faults_per_iteration",
                "",
                "{:,.0f}",
            ),
        ),
    ),
    "segment_loading": Bench(
        "segment_loading.py",
        "segmentation training with scenes read on demand (--cache-gb 0.05, --workers 1): peak memory and step rate "
        "on 20 and 200 generated rooms (medians of 5 interleaved runs of 12 steps, with ranges)",
        figures=(
            Figure("peak memory, 20 rooms", "scenes.20.peak_mib", "MiB", "{:.0f}", readme=True),
            Figure("peak memory, 200 rooms", "scenes.200.peak_mib", "MiB", "{:.0f}", readme=True),
            Figure("all 200 rooms' voxels (what eager loading held)", "scenes.200.all_voxels_mib", "MiB", "{:.0f}"),
            Figure("steps per second, 20 rooms", "scenes.20.steps_per_second", "", "{:.2f}", readme=True),
            Figure("steps per second, 200 rooms", "scenes.200.steps_per_second", "", "{:.2f}", readme=True),
            Figure("200 / 20 rooms: peak memory", "peak_ratio", "x", "{:.2f}"),
            Figure("200 / 20 rooms: step rate", "rate_ratio", "x", "{:.2f}"),
        ),
    ),
    "segment_split": Bench(
        "segment_split.py",
        "apps/segment.py train on the train split of 30 generated rooms and eval on the val split (its own seeded "
        "80/10/10 split; Res16UNet14A at 5 cm, features none, 300 steps at batch 2)",
        figures=(
            Figure("val mIoU", "val_miou", "", "{:.1%}", readme=True),
            Figure("val IoU, wall", "val_per_class_iou.wall", "", "{:.1%}"),
            Figure("val IoU, floor", "val_per_class_iou.floor", "", "{:.1%}"),
            Figure("val IoU, chair", "val_per_class_iou.chair", "", "{:.1%}"),
            Figure("val IoU, table", "val_per_class_iou.table", "", "{:.1%}"),
            Figure("val mIoU of the majority class everywhere", "majority_miou", "", "{:.1%}", readme=True),
        ),
    ),
    "train_scale": Bench(
        "train_scale.py",
        "segmentation training throughput at 1 and 2 threads and 2 ranks of 1 thread (Res16UNet14A, batch 2 of "
        "generated rooms at 5 cm; medians of 10 steps after 3 warm-up, 3 interleaved runs, with ranges), and each "
        "task's --preset paper schedule at this machine's measured step",
        figures=(
            Figure("voxels/s, 1 thread", "ways.1 thread.voxels_per_second", "", "{:,.0f}", readme=True),
            Figure("voxels/s, 2 threads", "ways.2 threads.voxels_per_second", "", "{:,.0f}", readme=True),
            Figure(
                "voxels/s, 2 ranks of 1 thread",
                "ways.2 ranks x 1 thread.voxels_per_second",
                "",
                "{:,.0f}",
                readme=True,
            ),
            Figure("2 threads / 1 thread", "ways.2 threads.vs_1_thread", "x"),
            Figure("2 ranks / 1 thread", "ways.2 ranks x 1 thread.vs_1_thread", "x"),
            Figure(
                "paper segmentation schedule, projected", "paper.segment.projected_days", "days", "{:,.1f}", readme=True
            ),
            Figure(
                "paper 3D classification schedule, projected",
                "paper.classify-3d.projected_days",
                "days",
                "{:,.1f}",
                readme=True,
            ),
            Figure(
                "paper 2D classification schedule, projected",
                "paper.classify-2d.projected_days",
                "days",
                "{:,.1f}",
                readme=True,
            ),
        ),
    ),
    "svox2_agreement": Bench(
        "svox2_agreement.py",
        "our renderers against svox2's on converted scenes, both ways (worst of 3 views)",
        figures=(
            Figure(
                "svox2 grid -> ours (SH degree 2, kernel)",
                "psnr_db_worst_of_3_views.svox2 -> ours, SH basis 9, kernel",
                "dB",
                "{:.1f}",
                readme=True,
            ),
            Figure("ours -> svox2", "psnr_db_worst_of_3_views.ours -> svox2", "dB", "{:.1f}", readme=True),
            Figure(
                "svox2 grid with a per-axis radius (a box) -> ours, kernel",
                "psnr_db_worst_of_3_views.svox2 -> ours, per-axis radius [1.3, 0.7, 1.0], kernel",
                "dB",
                "{:.1f}",
                readme=True,
            ),
            Figure(
                "ours, a box -> svox2",
                "psnr_db_worst_of_3_views.ours -> svox2, a box (per-axis radius)",
                "dB",
                "{:.1f}",
                readme=True,
            ),
            Figure(
                "ours -> svox2, with MSI background",
                "psnr_db_worst_of_3_views.ours -> svox2, with MSI background",
                "dB",
                "{:.1f}",
            ),
            Figure(
                "svox2 -> ours, with MSI background (density 1)",
                "psnr_db_worst_of_3_views.svox2 -> ours, with MSI background (layer density 1.0)",
                "dB",
                "{:.1f}",
            ),
            Figure(
                "PeRFception release 128^3 (its own hooks, no config) -> ours, kernel",
                "psnr_db_worst_of_3_views.release 128^3 (PeRFception's hooks, no config) -> ours, kernel",
                "dB",
                "{:.1f}",
                readme=True,
            ),
            Figure(
                "PeRFception release 256^3 (its own hooks, no config) -> ours, kernel",
                "psnr_db_worst_of_3_views.release 256^3 (PeRFception's hooks, no config) -> ours, kernel",
                "dB",
                "{:.1f}",
            ),
            Figure(
                "ours -> release checkpoint -> PeRFception's on_load_checkpoint",
                "psnr_db_worst_of_3_views.ours -> release checkpoint -> PeRFception's on_load_checkpoint",
                "dB",
                "{:.1f}",
                readme=True,
            ),
        ),
    ),
    "bad_inputs": Bench(
        "bad_inputs.py",
        "every case of the bad-input catalogue through the real programs, one process each",
        figures=(
            Figure("cases ending clean", "clean", "", "{:d}", readme=True),
            Figure("cases", "cases", "", "{:d}", readme=True),
            Figure("tracebacks", "tracebacks", "", "{:d}", readme=True),
            Figure("accepted (should have been refused)", "accepted", "", "{:d}", readme=True),
            Figure("user files lost", "user_files_lost", "", "{:d}", readme=True),
            Figure("cases over the memory bound", "over_memory_bound", "", "{:d}", readme=True),
            Figure("largest peak memory of a case", "peak_mib_max", "MiB", "{:d}"),
        ),
    ),
    "paper_recipe": Bench(
        "paper_recipe.py",
        "the paper's co3d preset in full on the fox and its scannet preset in full on the kitchen (hours on 2 cores; "
        "resumable)",
        figures=tuple(
            f
            for case, what in (("fox_co3d", "fox, co3d preset"), ("kitchen_scannet", "kitchen, scannet preset"))
            for f in _recipe_figures(case, what)
        ),
    ),
    "fit_memory": Bench(
        "fit_memory.py",
        "peak memory of a 256^3 object fit end to end",
        figures=(
            Figure("peak resident memory", "peak_rss_gib", "GiB", readme=True),
            Figure("bytes per voxel of the largest grid above the imports", "bytes_per_voxel", "B", "{:.0f}"),
        ),
    ),
    "fit_step_profile": Bench("fit_step_profile.py", "where a 256^3 training step's time goes"),
    "classify_synthetic": Bench(
        "classify_synthetic.py",
        "classification on generated objects with a background bias (the paper's claims), mean and std over 5 "
        "training seeds, verdicts by Welch's t-test",
        figures=(
            Figure("test scenes (classes of 5; chance 20 %)", "test_scenes", "", "{:d}"),
            *(
                f
                for key, what in (
                    ("3d.none", "3D, no features"),
                    ("3d.SH+D", "3D, SH+D"),
                    ("2d.p0", "2D, no background augmentation"),
                    ("2d.p0.5", "2D, background augmentation p=0.5"),
                    ("2d.p1", "2D, p=1"),
                )
                for f in (
                    Figure(f"{what}: top-1 on the held-out scenes", f"{key}.acc1", "", "{:.1%}", readme=True),
                    Figure(f"{what}: its std over the seeds", f"{key}.acc1_std", "", "{:.1%}"),
                )
            ),
            Figure("does SH+D beat no features in 3D", "verdicts.3D: does SH+D beat none", "", "{}", readme=True),
            Figure(
                "does background augmentation p=0.5 beat none in 2D",
                "verdicts.2D: does background augmentation p=0.5 beat p=0",
                "",
                "{}",
                readme=True,
            ),
            Figure("does p=1 beat none in 2D", "verdicts.2D: does p=1 beat p=0", "", "{}"),
        ),
    ),
    "segment_synthetic": Bench(
        "segment_synthetic.py",
        "3D segmentation end to end on generated rooms, held-out mIoU, mean and std over 5 training seeds, verdicts "
        "by Welch's t-test",
        figures=(
            Figure("held-out rooms", "test_rooms", "", "{:d}"),
            Figure("majority-class baseline: held-out mIoU", "majority_miou", "", "{:.1%}"),
            *(
                f
                for mode in ("none", "SH+D")
                for f in (
                    Figure(f"features {mode}: held-out mIoU", f"modes.{mode}.heldout_miou", "", "{:.1%}", readme=True),
                    Figure(f"features {mode}: its std over the seeds", f"modes.{mode}.heldout_miou_std", "", "{:.1%}"),
                    Figure(
                        f"features {mode}: most one held-out room moves it",
                        f"modes.{mode}.one_room_shift",
                        "",
                        "{:.1%}",
                    ),
                )
            ),
            Figure("does SH+D beat no features", "verdict", "", "{}", readme=True),
            Figure("seconds end to end", "seconds", "s", "{:.0f}"),
        ),
    ),
    "background_step": Bench(
        "background_step.py",
        "the background model's training step at the co3d preset's size (16 x 512 x 1024 MSI, 5,000 rays), kernel "
        "against the PyTorch path",
        args=("--threads", "1", "2"),
        figures=(
            Figure("kernel, 2 threads", "threads.2.kernel.total", "ms", "{:.1f}"),
            Figure("PyTorch path, 2 threads", "threads.2.torch.total", "ms", "{:.1f}"),
            Figure("kernel speed-up, 2 threads", "threads.2.speedup", "x", "{:.1f}", readme=True),
            Figure("kernel, 1 thread", "threads.1.kernel.total", "ms", "{:.1f}"),
            Figure("kernel speed-up, 1 thread", "threads.1.speedup", "x", "{:.1f}"),
        ),
    ),
    "build_dataset": Bench("build_dataset.py", "the dataset builder under a kill, local pool and Ray"),
}


#: pathspecs of this script's own outputs, left out of the "uncommitted changes" check
OWN_OUTPUTS = (":!docs/results", ":!docs/results.md", ":!README.md")


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()


def machine(args: tuple = ()) -> dict:
    """The commit, date, CPU model and threads a result is measured on (the
    values a bench is given with ``--threads`` in ``args``, else torch's)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        threads = torch.get_num_threads()
    except ImportError:
        threads = os.cpu_count()
    if "--threads" in args:
        given = args[args.index("--threads") + 1 :]
        threads = " and ".join(a for a in given[: next((i for i, a in enumerate(given) if a.startswith("-")), None)])
    return {
        "commit": _git("rev-parse", "--short=12", "HEAD"),
        # What this script writes itself (the results, the page, the README's
        # table) is not a change to what the benches run.
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no", "--", ".", *OWN_OUTPUTS)),
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "threads": threads,
    }


def file_hash(path: Path) -> str | None:
    """The first 16 hex digits of a file's SHA-256, or None when it is gone."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError:
        return None


#: files that run in every bench but compute nothing it measures (the code log itself): never a reason to re-record
INSTRUMENTS = frozenset({"perfception/_code_log.py"})


def code_files(script: str, log: Path) -> dict:
    """The repository files a bench ran (its processes' ``PERFCEPTION_CODE_LOG``,
    :mod:`perfception._code_log`, and the bench script with ``bench/_common.py``), each with its hash."""
    names = set(log.read_text().split()) if log.is_file() else set()
    names |= {f"bench/{script}", "bench/_common.py"}
    # a module whose __file__ is relative (some of torch's) resolves into the repository without being there
    return {n: h for n in sorted(names - INSTRUMENTS) if (h := file_hash(REPO / n)) is not None}


def stale_files(rec: dict, root: Path | None = None) -> list | None:
    """The files a record depends on that differ in the tree (``root``,
    default the repository) now, changed or gone; None for a record made
    before records kept their code's hashes."""
    code = rec.get("code")
    if code is None:
        return None
    root = REPO if root is None else root
    return [n for n, h in code.items() if n not in INSTRUMENTS and file_hash(root / n) != h]


def freshness(rec: dict) -> str:
    """``current``, or why the record no longer describes this tree."""
    changed = stale_files(rec)
    if changed is None:
        return "stale: recorded before records kept their code's hashes"
    if not changed:
        return "current"
    more = f" and {len(changed) - 2} more" if len(changed) > 2 else ""
    return f"stale: {', '.join(f'`{c}`' for c in changed[:2])}{more} changed since"


def run(name: str, extra: tuple = ()) -> dict:
    """Run one bench with its own arguments and ``extra`` after them; write its record."""
    bench = BENCHES[name]
    args = (*bench.args, *extra)
    print(f"running bench/{bench.script} {' '.join(args)} ...", file=sys.stderr, flush=True)
    t = time.perf_counter()
    log = RESULTS / f".{name}.code.tmp"
    RESULTS.mkdir(parents=True, exist_ok=True)
    log.unlink(missing_ok=True)
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / bench.script), "--json", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "PERFCEPTION_CODE_LOG": str(log)},
    )
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        sys.exit(f"error: bench/{bench.script} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    start = proc.stdout.find("{")
    result = json.loads(proc.stdout[start:])
    record = {
        "bench": name,
        "args": list(args),
        "machine": machine(args),
        "seconds": round(seconds, 1),
        "result": result,
        "code": code_files(bench.script, log),
    }
    log.unlink(missing_ok=True)
    tmp = RESULTS / f".{name}.json.tmp"
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    tmp.replace(RESULTS / f"{name}.json")
    return record


def lookup(data, path: str):
    """``a.b.c`` into nested dicts; keys may hold dots: the longest key that matches wins."""
    if not isinstance(data, dict):
        return None
    if path in data:
        return data[path]
    for key in sorted(data, key=len, reverse=True):
        if path.startswith(key + "."):
            return lookup(data[key], path[len(key) + 1 :])
    return None


def formatted(fig: Figure, value) -> str | None:
    """``value`` in the figure's format and unit; a repeated figure (a
    ``{"median", "range"}`` dict, ``bench/_timing.spread``) as its median
    with the range after it."""
    if isinstance(value, dict) and set(value) == {"median", "range"}:
        median, (lo, hi) = formatted(fig, value["median"]), value["range"]
        return None if median is None else f"{median} (range {_number(fig, lo)}-{_number(fig, hi)})"
    if value is None or isinstance(value, (dict, list)):
        return None
    text = _number(fig, value)
    return f"{text} {fig.unit}".strip() if fig.unit not in ("x",) else f"{text}x"


def _number(fig: Figure, value) -> str:
    try:
        return fig.fmt.format(value)
    except (ValueError, TypeError):
        return str(value)


def flat(data, prefix: str = "") -> list:
    out = []
    if isinstance(data, dict):
        for k, v in data.items():
            out += flat(v, f"{prefix}{k}.")
    elif isinstance(data, (int, float)) and not isinstance(data, bool):
        out.append((prefix[:-1], data))
    return out


def _stamp(m: dict) -> str:
    dirty = " + uncommitted changes" if m.get("dirty") else ""
    return f"commit `{m['commit']}`{dirty}, {m['date']}, {m['cpu']}, {m['threads']} threads of {m['cores']} cores"


def page(records: dict) -> str:
    lines = [
        "# Results",
        "",
        "Written by `python bench/report.py` from the benchmarks' own `--json` output",
        "(`docs/results/*.json`); each section names the commit, date, CPU and threads",
        "its figures were measured on. Rerun one with `python bench/report.py --run NAME`.",
        "",
    ]
    for name, bench in BENCHES.items():
        lines += [f"## {name}", "", f"`bench/{bench.script}`: {bench.what}.", ""]
        rec = records.get(name)
        if rec is None:
            lines += ["Not run yet on this tree (`python bench/report.py --run " + name + "`).", ""]
            continue
        given = f" with `{' '.join(rec['args'])}`" if rec.get("args") else ""
        lines += [f"Measured at {_stamp(rec['machine'])}{given}; the bench took {rec['seconds']:.0f} s.", ""]
        lines += [f"Against this tree: {freshness(rec)}.", ""]
        rows = [(f.label, f.text(rec["result"])) for f in bench.figures]
        rows = [r for r in rows if r[1] is not None]
        if rows:
            lines += ["| figure | value |", "| --- | --- |"] + [f"| {a} | {b} |" for a, b in rows] + [""]
        every = flat(rec["result"])
        if every:
            lines += ["<details><summary>every number of the result</summary>", "", "| key | value |", "| --- | --- |"]
            lines += [f"| `{k}` | {v:.6g} |" for k, v in every] + ["", "</details>", ""]
    return "\n".join(lines)


def readme_table(records: dict) -> str:
    rows = []
    for name, bench in BENCHES.items():
        rec = records.get(name)
        if rec is None:
            continue
        for f in bench.figures:
            v = f.text(rec["result"]) if f.readme else None
            if v is not None:
                rows.append(
                    f"| {f.label} | {v} | `bench/{bench.script}` | `{rec['machine']['commit']}` | {freshness(rec)} |"
                )
    head = ["| result | value | measured by | commit | code |", "| --- | --- | --- | --- | --- |"]
    return "\n".join(head + rows)


def load_records() -> dict:
    """Every kept result, by bench name (``docs/results/NAME.json``)."""
    records = {}
    for p in sorted(RESULTS.glob("*.json")) if RESULTS.is_dir() else []:
        rec = json.loads(p.read_text())
        if rec.get("bench") in BENCHES:
            records[rec["bench"]] = rec
    return records


#: The README's results table with its markers (the table is group 1).
BLOCK = re.compile(re.escape(BEGIN) + r"(.*?)" + re.escape(END), flags=re.S)


def readme_block(text: str) -> str | None:
    """The table between the README's markers, or None without them."""
    m = BLOCK.search(text)
    return m.group(1).strip("\n") if m else None


def write_readme(table: str) -> None:
    text = README.read_text()
    if not BLOCK.search(text):
        sys.exit(f"error: {README} has no {BEGIN} ... {END} markers for the results table")
    new = BLOCK.sub(lambda _: f"{BEGIN}\n{table}\n{END}", text)
    if new != text:
        tmp = README.with_name(".README.md.tmp")
        tmp.write_text(new)
        tmp.replace(README)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", nargs="*", default=[], metavar="NAME", help="run these benchmarks first")
    ap.add_argument("--run-all", action="store_true", help="run every benchmark first")
    ap.add_argument("--list", action="store_true", help="name the benchmarks and exit")
    ap.add_argument(
        "--args",
        default="",
        metavar="ARGS",
        help="more arguments for the one benchmark of --run, e.g. --args='--only kitchen_scannet' (kept in its record)",
    )
    args = ap.parse_args()
    if args.list:
        print("\n".join(f"{n:<20} {b.what}" for n, b in BENCHES.items()))
        return
    unknown = [n for n in args.run if n not in BENCHES]
    if unknown:
        sys.exit(f"error: no benchmark {unknown[0]!r}; --list names them")
    extra = tuple(shlex.split(args.args))
    if extra and (args.run_all or len(args.run) != 1):
        sys.exit("error: --args goes with exactly one --run NAME")
    for name in BENCHES if args.run_all else args.run:
        run(name, extra)
    records = load_records()
    PAGE.parent.mkdir(parents=True, exist_ok=True)
    PAGE.write_text(page(records))
    write_readme(readme_table(records))
    print(
        f"wrote {PAGE.relative_to(REPO)} ({len(records)} of {len(BENCHES)} benchmarks) and the README's results table"
    )


if __name__ == "__main__":
    main()
