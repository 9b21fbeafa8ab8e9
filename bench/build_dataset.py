#!/usr/bin/env python3
"""The dataset builder under a kill: 8 generated scenes, 2 workers.

    python bench/build_dataset.py [--json] [--keep DIR] [--no-ray]

Four rooms (ScanNet layout, 30 frames at 80x60, depth init) and four
objects (NeRF layout, 48 views at 64x64, on white), fitted with their
kinds' presets cut to 300 steps at 32^3 -> 64^3 (checkpoints every 100
steps). Three builds of the same manifest, one after the other:

1. without a kill (``seconds_without_kill``);
2. killed with SIGKILL (the driver; its workers die with it) as soon as a
   scene not yet done has a checkpoint and another scene is done, then
   the same command again until it finishes (``seconds``: both runs);
3. on the Ray engine (a local Ray started by the command).

Reported: every scene ``done`` exactly once in build 2 (``done``),
``fitted_twice`` (done scenes that a later run fitted again: must be 0),
``resumed`` (scenes whose fit continued from a checkpoint),
``restarted`` (killed before their first checkpoint: fitted from step 0
again, losing at most ``checkpoint-every`` steps), the compression rate
(1 - scene files / source bytes), and whether the Ray build reached the
same states with the same PSNR (``ray_matches_local``, ``ray_max_psnr_diff_db``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from _common import emit

from perfception.geometry.synthetic import ObjectConfig, RoomConfig, generate_object, generate_room
from testkit.data_paths import app_command

ROOMS, OBJECTS = 4, 4
OPTIONS = [
    *(
        "--workers 2 --quiet --fit.steps 300 --fit.resolution 32 --fit.upsample-steps 150 "
        "--fit.image-size native --fit.holdout every:8 --fit.checkpoint-every 100 "
        "--fit.background.layers 0 --fit.background.color white "
        "--fit.background.eval-color white --init.image-size native "
        "--init.grid-resolution 64 --random-poses 10 --poses.longest-side 64 "
        "--poses.max-translation 1 --min-frames 8"
    ).split(),
]


def make_captures(root: Path) -> Path:
    rows = ["id,path,kind,label"]
    for i in range(ROOMS):
        generate_room(root / f"room{i}", RoomConfig(seed=i + 1), frames=30, width=80, height=60)
        rows.append(f"room{i},room{i},scannet,room")
    for i in range(OBJECTS):
        generate_object(root / f"object{i}", ObjectConfig(seed=i + 1), views=48, width=64, height=64)
        rows.append(f"object{i},object{i},nerf,object")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    return root / "manifest.csv"


def command(manifest: Path, out: Path, *extra: str) -> list[str]:
    return app_command("build_dataset", "--manifest", manifest, "--out", out, *OPTIONS, *extra)


def run(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def records(out: Path) -> list[dict]:
    path = out / "status.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []


def killed_build(manifest: Path, out: Path) -> tuple[float, list[str]]:
    """Run, SIGKILL the driver once a checkpoint of an unfinished scene
    exists and a scene is done, then run again to the end."""
    t = time.perf_counter()
    proc = subprocess.Popen(command(manifest, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    victims: list[str] = []
    while proc.poll() is None:
        done = {r["id"] for r in records(out) if r["state"] == "done"}
        ckpts = (
            [p.parents[1].name for p in (out / "work").glob("*/fit/checkpoint.pt")] if (out / "work").exists() else []
        )
        victims = [c for c in ckpts if c not in done]
        if done and victims:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            break
        time.sleep(0.05)
    first = time.perf_counter() - t
    if not victims:
        raise SystemExit("the build finished before it could be killed; make the scenes larger")
    time.sleep(0.5)  # the workers' death signal
    return first + run(command(manifest, out)), victims


def log_counts(out: Path, sid: str) -> dict:
    text = (out / "logs" / f"{sid}.log").read_text()
    return {
        "from_zero": text.count(f"scene {sid}: fitting from step 0"),
        "continued": text.count(f"scene {sid}: continuing the fit"),
        "done": text.count(f"scene {sid}: done"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", default=None, help="keep the captures and datasets in this folder")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray build")
    args = ap.parse_args()
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="perfception_build_"))
    shutil.rmtree(root / "ds_ref", ignore_errors=True)
    shutil.rmtree(root / "ds_kill", ignore_errors=True)
    shutil.rmtree(root / "ds_ray", ignore_errors=True)
    t = time.perf_counter()
    manifest = make_captures(root / "captures")
    gen_seconds = time.perf_counter() - t

    seconds_ref = run(command(manifest, root / "ds_ref"))
    seconds_kill, victims = killed_build(manifest, root / "ds_kill")
    recs = records(root / "ds_kill")
    ids = [ln.split(",")[0] for ln in manifest.read_text().splitlines()[1:]]
    done_lines = {i: sum(r["id"] == i and r["state"] == "done" for r in recs) for i in ids}
    counts = {i: log_counts(root / "ds_kill", i) for i in ids}
    # done scenes a later run fitted again: more than one fit that ran to its end
    fitted_twice = sum(c["done"] > 1 or done_lines[i] > 1 for i, c in counts.items())
    resumed = sum(c["continued"] > 0 for c in counts.values())
    restarted = sum(c["from_zero"] > 1 for c in counts.values())
    stats = json.loads((root / "ds_kill" / "stats.json").read_text())["all"]
    leftovers = [p.name for p in (root / "ds_kill" / "scenes").iterdir() if p.name.startswith(".")]

    result = {
        "scenes": len(ids),
        "done": sum(v == 1 for v in done_lines.values()),
        "fitted_twice": fitted_twice,
        "resumed": resumed,
        "restarted": restarted,
        "killed_while_fitting": victims,
        "half_written_folders": len(leftovers),
        "seconds": seconds_kill,
        "seconds_without_kill": seconds_ref,
        "kill_overhead": seconds_kill / seconds_ref,
        "compression": stats["compression"],
        "compression_folders": stats["compression_folders"],
        "psnr_mean": stats["psnr_mean"],
        "generate_seconds": gen_seconds,
    }
    lines = [
        f"{result['done']}/{len(ids)} scenes done exactly once after a SIGKILL while {', '.join(victims)} fitted;"
        f" fitted twice {fitted_twice}, resumed from a checkpoint {resumed}, restarted from step 0 {restarted}",
        f"build with the kill {seconds_kill:.1f} s vs {seconds_ref:.1f} s without ({result['kill_overhead']:.2f}x)",
        f"compression {stats['compression'] * 100:.1f} % (scene files), {stats['compression_folders'] * 100:.1f} % "
        f"(whole folders); PSNR mean {stats['psnr_mean']:.2f} dB",
    ]
    if not args.no_ray:
        seconds_ray = run(command(manifest, root / "ds_ray", "--engine", "ray"))
        ref = {r["id"]: r for r in records(root / "ds_ref")}
        ray = {r["id"]: r for r in records(root / "ds_ray")}
        same = set(ref) == set(ray) and all(ref[i]["state"] == ray[i]["state"] for i in ref)
        # a scene with no PSNR on either side (defective, failed) is compared by state only, never as 0 dB
        both = [i for i in ref if i in ray]
        missing = [
            i for i in both if (ref[i]["metrics"].get("psnr") is None) != (ray[i]["metrics"].get("psnr") is None)
        ]
        diffs = [
            abs(ref[i]["metrics"]["psnr"] - ray[i]["metrics"]["psnr"])
            for i in both
            if ref[i]["metrics"].get("psnr") is not None and ray[i]["metrics"].get("psnr") is not None
        ]
        result.update(
            ray_matches_local=same and not missing,
            ray_max_psnr_diff_db=max(diffs) if diffs else None,
            ray_psnr_missing_on_one_side=missing,
            seconds_ray=seconds_ray,
        )
        worst = "none compared" if not diffs else f"{result['ray_max_psnr_diff_db']:.3f} dB"
        lines.append(
            f"ray engine: same states {same}, largest PSNR difference {worst}"
            + (f", PSNR on one side only for {', '.join(missing)}" if missing else "")
            + f", {seconds_ray:.1f} s"
        )
    emit(result, args.json, lines)
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
