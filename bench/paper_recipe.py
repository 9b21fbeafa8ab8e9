#!/usr/bin/env python3
"""The paper's fitting recipes run to the end, as users run them.

    python bench/paper_recipe.py [--json] [--only fox_co3d|kitchen_scannet] [--work DIR] [--steps N]

* ``fox_co3d``: ``apps/fit.py FOX --preset co3d`` in full (128^3 for 25,600
  steps, upsampled to 256^3, 51,200 more; batch 5,000; the background
  model; 800 px) on the shared instant-ngp fox capture (every 10th photo
  held out);
* ``kitchen_scannet``: ``apps/init_from_depth.py`` at 256^3 then
  ``apps/fit.py --preset scannet`` in full (256^3 from the depth init,
  51,200 steps, batch 5,000, one prune at 25,600; 640x480) on the 7-Scenes
  kitchen (colour intrinsics 525 px; 20 frames held out evenly).

Each runs the programs in child processes (so the peak resident memory is
the fit's own: each child's ``ru_maxrss``, from ``wait4``) with ``--resume``:
stop it at any time and run the same command again to continue (``--work``
keeps the runs; the default is ``outputs/paper_recipe``). Hours on 2 cores.
Every invocation appends its wall seconds and its children's peak to
``WORK/NAME.runs.jsonl``, so the figures cover all the invocations a case took.

Reported per case: held-out ``psnr_mean``, ``ssim_mean``, ``lpips_mean``
(LPIPS-VGG) and ``lpips_alex_mean``, ``seconds`` (wall time summed over the
invocations, ``invocations`` of them; ``train_seconds`` the fit's own, summed
over resumes), ``peak_rss_gb`` (GiB, the largest child of any invocation),
``scene_bytes``, and what each
stage of the schedule buys: the first held-out view's PSNR (``--eval-every``
probe) just before each upsample or prune and at the end, and the step at
which that probe first came within 0.1 dB of its final value
(``converged_step``): where that is far before the end, the preset is
slower than its quality needs, and the figure says by how much.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _common import FOX, KITCHEN, KITCHEN_COLOR_K, REPO, emit, require

from perfception.radiance.config import FitConfig

PROBE_EVERY = 1280  # divides every event step of both presets
K = ",".join(f"{v:g}" for v in KITCHEN_COLOR_K)


def _run(cmd: list) -> int:
    """Run one program to its end; its peak resident memory in KiB (Linux ``ru_maxrss``)."""
    proc = subprocess.Popen([sys.executable, *map(str, cmd)], cwd=REPO)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        sys.exit(f"error: {' '.join(map(str, cmd[:2]))} failed ({proc.returncode})")
    return usage.ru_maxrss


def _steps(steps: int | None) -> list:
    return ["--steps", str(steps)] if steps else []


def fox_co3d(work: Path, steps: int | None) -> tuple:
    """The fit's folder and the largest child's peak (KiB)."""
    out = work / "fox_co3d"
    peak = _run(
        [
            "apps/fit.py",
            require(FOX, "the fox sample"),
            "--out",
            out,
            *"--preset co3d --resume --eval-every".split(),
            PROBE_EVERY,
            "--quiet",
            *_steps(steps),
        ]
    )
    return out, peak


def kitchen_scannet(work: Path, steps: int | None) -> tuple:
    """The fit's folder and the largest child's peak (KiB)."""
    src = require(KITCHEN, "the kitchen sample")
    init, out = work / "kitchen_init", work / "kitchen_scannet"
    peak = 0
    if not (init / "grid.npz").is_file():
        peak = _run(
            [
                "apps/init_from_depth.py",
                src,
                "--color-intrinsics",
                K,
                "--out",
                init,
                *"--image-size 640x480 --grid-resolution 256 --quiet".split(),
            ]
        )
    peak = max(
        peak,
        _run(
            [
                "apps/fit.py",
                src,
                "--color-intrinsics",
                K,
                "--init",
                init / "grid.npz",
                "--out",
                out,
                *"--preset scannet --resume --eval-every".split(),
                PROBE_EVERY,
                "--quiet",
                *_steps(steps),
            ]
        ),
    )
    return out, peak


def invocations(log: Path, seconds: float, peak_kb: int) -> list:
    """Append this invocation to the case's log; every invocation so far."""
    entry = {"date": time.strftime("%Y-%m-%d %H:%M %Z"), "seconds": round(seconds, 1), "peak_rss_gb": peak_kb / 1024**2}
    with log.open("a") as f:
        f.write(json.dumps(entry) + "\n")
    return [json.loads(x) for x in log.read_text().splitlines() if x.strip()]


def stages(folder: Path) -> dict:
    """The probe's PSNR before each event and at the end, and when it converged."""
    config = FitConfig.from_json(json.loads((folder / "config.json").read_text()))
    log = [json.loads(x) for x in (folder / "train_log.jsonl").read_text().splitlines() if x.strip()]
    probes = [(e["step"], e["test_psnr"]) for e in log if "test_psnr" in e]
    events = sorted(
        {("upsample", s) for s in config.grid.upsample_steps} | {("prune", s) for s in config.grid.prune_steps},
        key=lambda e: e[1],
    )
    out = []
    for name, step in events:
        before = [p for s, p in probes if s <= step]
        out.append({"before": name, "step": step, "probe_psnr": before[-1] if before else None})
    final = probes[-1][1] if probes else None
    converged = next((s for s, p in probes if final is not None and p >= final - 0.1), None)
    out.append({"before": "end", "step": config.steps, "probe_psnr": final})
    return {"stages": out, "converged_step": converged, "steps": config.steps}


def summary(folder: Path, runs: list) -> dict:
    m = json.loads((folder / "metrics.json").read_text())
    return {
        **{
            k: m.get(k)
            for k in (
                "psnr_mean",
                "ssim_mean",
                "lpips_mean",
                "lpips_alex_mean",
                "train_seconds",
                "num_voxels",
                "resolution",
                "test_views",
            )
        },
        "seconds": sum(r["seconds"] for r in runs),
        "invocations": len(runs),
        "peak_rss_gb": max(r["peak_rss_gb"] for r in runs),
        "scene_bytes": m.get("file_bytes"),
        **stages(folder),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", choices=["fox_co3d", "kitchen_scannet"])
    ap.add_argument("--work", type=Path, default=REPO / "outputs" / "paper_recipe")
    ap.add_argument(
        "--steps", type=int, default=None, help="a shorter schedule (the preset rescaled), to try the bench"
    )
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    result, lines = {}, []
    for name, fn in (("fox_co3d", fox_co3d), ("kitchen_scannet", kitchen_scannet)):
        if args.only not in (None, name):
            continue
        t = time.perf_counter()
        folder, peak = fn(args.work, args.steps)
        r = summary(folder, invocations(args.work / f"{name}.runs.jsonl", time.perf_counter() - t, peak))
        result[name] = r
        lp = "-" if r["lpips_mean"] is None else f"{r['lpips_mean']:.3f}"
        lines.append(
            f"{name}: PSNR {r['psnr_mean']:.2f} dB, SSIM {r['ssim_mean']:.3f}, LPIPS-VGG {lp}; {r['seconds']:.0f} s "
            f"in {r['invocations']} run(s) ({r['train_seconds']:.0f} s training), peak {r['peak_rss_gb']:.2f} GiB, "
            f"scene {r['scene_bytes'] / 1e6:.1f} MB"
        )
        for s in r["stages"]:
            p = "-" if s["probe_psnr"] is None else f"{s['probe_psnr']:.2f} dB"
            lines.append(f"    probe PSNR before {s['before']} (step {s['step']}): {p}")
        if r["converged_step"] is not None:
            lines.append(
                f"    within 0.1 dB of the final probe from step {r['converged_step']} of {r['steps']} "
                f"({100 * r['converged_step'] / r['steps']:.0f} %)"
            )
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
