#!/usr/bin/env python3
"""Peak memory of a 256^3 object fit, end to end, against what it must hold.

    python bench/fit_memory.py [--json] [--steps N] [--capture PATH] [--max-image-side PX]

Runs ``apps/fit.py CAPTURE --preset co3d --steps N --max-image-side PX`` in
a child process (default: the fox sample, 50 photos; PX = 800, the preset's
own; N = 240, so the co3d schedule, rescaled, upsamples its dense 128^3
start to 256^3 at step 80, and the evaluation and the scene file follow)
and reports the child's peak resident memory (``ru_maxrss``). Beside it, in the same run: a child that
only imports what the fit imports (the interpreter, torch, Open3D), and the
state a fit cannot do without: per voxel the density and 27 SH (112 bytes),
their gradients (112) and RMSProp's running squares (112).

JSON keys: ``peak_rss_gib``, ``import_rss_gib`` (GiB), ``voxels`` (at the end), ``voxels_at_peak``, ``resolution``,
``bytes_per_voxel`` ((peak - import) / voxels_at_peak), ``state_bytes_per_voxel``
(336), ``max_image_side``, ``psnr_mean``, ``seconds``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, SHARED_DATA, emit, require

FOX = SHARED_DATA / "ingp-fox-50"
STATE_BYTES = 3 * 4 * 28


def child_peak_kb(cmd: list[str]) -> tuple[int, float]:
    """Run ``cmd`` (fails loudly) and return its peak RSS in kB and its seconds.
    Each measurement is a fresh child, and ru_maxrss of RUSAGE_CHILDREN is the
    largest over waited children: so the import-only child runs first."""
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=REPO)
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=240)
    ap.add_argument("--capture", type=Path, default=FOX)
    ap.add_argument("--max-image-side", type=int, default=800)
    args = ap.parse_args()
    capture = require(args.capture, "the capture")
    imports = "import torch, open3d; import perfception.apps.fit"
    import_kb, _ = child_peak_kb([sys.executable, "-c", imports])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fit"
        fit = [sys.executable, "apps/fit.py", str(capture), "--out", str(out), "--preset", "co3d"]
        fit += ["--steps", str(args.steps), "--max-image-side", str(args.max_image_side), "--quiet"]
        peak_kb, seconds = child_peak_kb(fit)
        metrics = json.loads((out / "metrics.json").read_text())
        log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines() if line.strip()]
    voxels = int(metrics["num_voxels"])
    # the peak comes when the grid is largest (after the upsample, before pruning): count the voxels there
    at_peak = max([int(e.get("voxels", 0)) for e in log] + [voxels])
    result = {
        "peak_rss_gib": peak_kb / 1024**2,
        "import_rss_gib": import_kb / 1024**2,
        "voxels": voxels,
        "voxels_at_peak": at_peak,
        "resolution": int(metrics["resolution"]),
        "bytes_per_voxel": (peak_kb - import_kb) * 1024 / max(at_peak, 1),
        "state_bytes_per_voxel": STATE_BYTES,
        "max_image_side": args.max_image_side,
        "psnr_mean": metrics["psnr_mean"],
        "seconds": seconds,
    }
    emit(
        result,
        args.json,
        [
            f"co3d preset, {args.steps} steps, {capture.name} at {args.max_image_side} px: "
            f"{voxels} voxels at {result['resolution']}^3 at the end, {at_peak} at the largest",
            f"peak RSS {result['peak_rss_gib']:.2f} GiB (imports alone {result['import_rss_gib']:.2f} GiB)",
            f"{result['bytes_per_voxel']:.0f} bytes per voxel of the largest grid above the imports; "
            f"the state a fit must hold is {STATE_BYTES} (values, gradients, RMSProp)",
            f"{seconds:.0f} s end to end; held-out {result['psnr_mean']:.2f} dB",
        ],
    )


if __name__ == "__main__":
    main()
