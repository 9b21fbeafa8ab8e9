"""Build a PeRFception dataset: many captures in, one folder of fitted scenes out, resumable.

    python apps/build_dataset.py --out DATASET (--manifest FILE | --scannet ROOT | --co3d ROOT [--categories a,b]
                                 | --folders ROOT) [--engine local --workers N | --engine ray [--address ADDR]]
                                 [--shard I/N] [--retry-failed] [--fit.steps N ...] [--init.grid-resolution R ...]

Each scene: read -> depth init (RGB-D kinds) -> fit (its kind's preset; --fit.*
options override every preset) -> held-out evaluation -> quality gate
(--min-psnr, --max-lpips) -> voxel labels (ScanNet scans with a labelled mesh) ->
random-pose renders with fg/bg/mask layers (object kinds) ->
DATASET/scenes/<id>/. DATASET/status.jsonl gets one line per finished
attempt; dataset.json, stats.json, stats.md and the PNG plots are rewritten
at the end. Run the same command again to continue: done scenes are
skipped, a killed scene continues from its checkpoint, failed scenes are
retried with --retry-failed. Exit status 1 when a scene failed this run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from perfception.cli import ConfigOptions, run_app
from perfception.dataset import BuildConfig, EngineConfig, build_dataset, load_entries
from perfception.dataset.manifest import parse_shard
from perfception.radiance.config import SHORT_FLAGS, FitConfig
from perfception.radiance.presets import PRESETS, with_overrides

BUILD = ConfigOptions(
    BuildConfig, exclude=("fit_overrides", "init.tsdf.max_depth", "poses.count"), title="scene conversion"
)
ENGINE = ConfigOptions(EngineConfig, title="engine")
FIT = ConfigOptions(
    FitConfig,
    exclude=("preset",),
    prefix="fit.",
    short=SHORT_FLAGS,
    title="fit options applied over every kind's preset (defaults shown are the quick preset's)",
)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="the dataset folder (created; an existing one is continued)")
    src = ap.add_argument_group("input (exactly one)")
    src.add_argument(
        "--manifest", help="CSV or JSON-lines file: id, path, kind, [label, split, preset, reader options]"
    )
    src.add_argument("--scannet", metavar="ROOT", help="every scans/sceneXXXX_XX (export folder or .sens) under ROOT")
    src.add_argument("--co3d", metavar="ROOT", help="every sequence of every category under ROOT (label: the category)")
    src.add_argument("--categories", help="CO3D: only these categories (comma list)")
    src.add_argument("--folders", metavar="ROOT", help="every capture folder the readers recognise under ROOT")
    ap.add_argument(
        "--shard", metavar="I/N", help="build only every N-th scene from the I-th (0-based), for job arrays"
    )
    ap.add_argument("--retry-failed", action="store_true", help="run scenes whose last attempt failed again")
    ap.add_argument("--list", action="store_true", help="print the scenes and their state, build nothing")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    BUILD.add_to(ap, BuildConfig())
    ENGINE.add_to(ap, EngineConfig())
    FIT.add_to(ap, PRESETS["quick"])
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cats = [c for c in args.categories.split(",") if c] if args.categories else None
    entries = load_entries(args.manifest, args.scannet, args.co3d, args.folders, cats)
    config = BUILD.build(args, BuildConfig(fit_overrides=FIT.overrides(args)))
    for name in sorted({e.preset or getattr(config, f"{e.kind}_preset") for e in entries}):
        FIT.build(args, PRESETS[name], apply=with_overrides)  # a bad override fails here, before any work
    engine = ENGINE.build(args, EngineConfig())
    shard = parse_shard(args.shard)
    if args.list:
        return _list(entries, Path(args.out))
    summary = build_dataset(
        entries,
        Path(args.out),
        config,
        engine,
        shard=shard,
        retry_failed=args.retry_failed,
        show_progress=not args.quiet,
    )
    states: dict = {}
    for s in summary.states.values():
        states[s] = states.get(s, 0) + 1
    a = summary.stats["all"]
    print(
        f"{len(summary.ran)} scene(s) built this run in {summary.seconds:.0f} s; dataset: "
        + ", ".join(f"{v} {k}" for k, v in sorted(states.items()))
        + (f"; {len(summary.busy)} left to another builder" if summary.busy else "")
    )
    if a["scenes"]:
        comp = f", compression {a['compression'] * 100:.1f} %" if a["compression"] is not None else ""
        print(f"done scenes: PSNR mean {a['psnr_mean']:.2f} dB, median {a['psnr_median']:.2f} dB{comp}")
    for o in summary.failures:
        print(f"failed {o.id}: {o.reason} (log: {Path(args.out) / 'logs' / (o.id + '.log')})", file=sys.stderr)
    print(f"wrote {args.out}/: dataset.json status.jsonl stats.json stats.md psnr.png seconds.png scenes/")
    return 1 if summary.failures else 0


def _list(entries, out: Path) -> int:
    from perfception.dataset import DatasetLayout, StatusLog

    latest = StatusLog(DatasetLayout(out).status).latest()
    for e in entries:
        rec = latest.get(e.id)
        state = rec.state if rec else "to do"
        print(f"{e.id}\t{e.kind}\t{e.label or '-'}\t{state}\t{e.path}")
    return 0


if __name__ == "__main__":
    run_app(main)
