"""The dataset builder's driver: which scenes to run, the engine that runs
them, the status file, the index and the stats.

Re-running the same build skips done (and rejected, defective) scenes,
continues a killed scene from its checkpoint, and retries failed scenes only
when asked. Only the driver writes status lines (one per finished attempt),
so the status file says exactly what happened, whatever was killed when.
"""

from __future__ import annotations

import fcntl
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from ..progress import Progress
from ..run.folder import claim, finish
from .engine import BUSY, EngineConfig, run_jobs
from .index import write_index
from .job import BuildConfig, SceneOutcome
from .layout import DatasetLayout
from .manifest import SceneEntry, read_manifest, select_shard, write_manifest
from .stats import write_stats
from .status import StatusLog, StatusRecord


@dataclass
class BuildSummary:
    """What one run of the builder did.

    Attributes:
        ran: the outcome of every scene run this time, in finishing order.
        skipped: scene ids left alone (finished earlier, or failed without
            ``retry_failed``), by their state.
        busy: scenes another builder was working on.
        states: every scene's latest state after the run (the whole dataset).
        seconds: the run's wall time.
        stats: the dataset's stats after the run.
    """

    ran: list[SceneOutcome] = field(default_factory=list)
    skipped: dict = field(default_factory=dict)
    busy: list[str] = field(default_factory=list)
    states: dict = field(default_factory=dict)
    seconds: float = 0.0
    stats: dict = field(default_factory=dict)

    @property
    def failures(self) -> list[SceneOutcome]:
        return [o for o in self.ran if o.state == "failed"]


def plan(entries: Sequence[SceneEntry], latest: dict, retry_failed: bool) -> tuple[list[SceneEntry], dict]:
    """The entries to run now, and the ids skipped by state."""
    todo, skipped = [], {}
    for e in entries:
        rec = latest.get(e.id)
        if rec is None or (rec.state == "failed" and retry_failed):
            todo.append(e)
        else:
            skipped.setdefault(rec.state, []).append(e.id)
    return todo, skipped


def build_dataset(
    entries: Sequence[SceneEntry],
    dataset,
    config: BuildConfig = BuildConfig(),
    engine: EngineConfig = EngineConfig(),
    *,
    shard: tuple[int, int] | None = None,
    retry_failed: bool = False,
    show_progress: bool = True,
    echo: Callable[[str], None] | None = None,
) -> BuildSummary:
    """Build (or continue building) ``dataset`` from ``entries``: each scene
    of the shard that has no status yet (and failed ones with
    ``retry_failed``) runs on ``engine``; each finished attempt is one status
    line; then ``dataset.json`` and the stats are rewritten. ``echo`` gets
    one line per finished scene (stderr by default)."""
    echo = echo or (lambda s: print(s, file=sys.stderr, flush=True))
    layout = DatasetLayout(claim(dataset, "build-dataset", shared=True))  # shards build one dataset at once
    _check_same_entries(layout, entries)
    write_manifest(layout.manifest, entries)
    status = StatusLog(layout.status)
    todo, skipped = plan(select_shard(entries, shard), status.latest(), retry_failed)
    summary = BuildSummary(skipped=skipped)
    start = time.perf_counter()
    if skipped:
        echo("skipping " + ", ".join(f"{len(v)} {k}" for k, v in sorted(skipped.items())) + " scene(s) of earlier runs")
    bar = Progress(len(todo), "scenes", enabled=show_progress, log_every=100 / max(1, len(todo)))
    counts: dict = {}

    def on_result(entry: SceneEntry, outcome: SceneOutcome) -> None:
        if outcome.state == BUSY:
            summary.busy.append(entry.id)
            echo(f"{entry.id}: left alone ({outcome.reason})")
        else:
            status.append(StatusRecord(outcome.id, outcome.state, outcome.reason, outcome.seconds, outcome.metrics))
            summary.ran.append(outcome)
            psnr = outcome.metrics.get("psnr")
            figure = f", {psnr:.2f} dB" if psnr is not None else ""
            why = f": {outcome.reason}" if outcome.reason else ""
            echo(f"{entry.id}: {outcome.state}{figure} in {outcome.seconds:.0f} s{why}")
        counts[outcome.state] = counts.get(outcome.state, 0) + 1
        bar.update(postfix=" ".join(f"{k} {v}" for k, v in sorted(counts.items())))

    try:
        run_jobs(todo, layout.root, config, engine, on_result)
    except KeyboardInterrupt:
        echo(
            f"stopped after {len(summary.ran)} scene(s); the same command continues the build (killed fits resume "
            "from their checkpoints)"
        )
        raise
    finally:
        bar.close()
        index = _write_index(layout, config)
        summary.stats = write_stats(layout, index)
        summary.states = {sid: r.state for sid, r in status.latest().items()}
        summary.seconds = time.perf_counter() - start
    finish(layout.root)
    return summary


def _write_index(layout: DatasetLayout, config: BuildConfig) -> dict:
    """The index and stats from the whole manifest, under a lock so that
    shards finishing together write one after the other."""
    with open(layout.root / ".index.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        entries = read_manifest(layout.manifest, check_paths=False) if layout.manifest.is_file() else []
        return write_index(layout, entries, config.to_json())


def _check_same_entries(layout: DatasetLayout, entries: Sequence[SceneEntry]) -> None:
    """A dataset folder holds one build: an id the folder already has with
    another capture is refused (it would mix two scenes under one name)."""
    if not layout.manifest.is_file():
        return
    before = {e.id: e for e in read_manifest(layout.manifest, check_paths=False)}
    for e in entries:
        old = before.get(e.id)
        if old is not None and os.path.abspath(old.path) != os.path.abspath(e.path):
            raise InputError(
                layout.manifest,
                f"scene {e.id} was built from {old.path}, now given as {e.path}",
                "build into another ${out}, or give the scene another id",
            )


def load_entries(
    manifest=None, scannet=None, co3d=None, folders=None, categories: Sequence[str] | None = None
) -> list[SceneEntry]:
    """The entries of exactly one source: a manifest file or a data set root."""
    from .manifest import discover_co3d, discover_folders, discover_scannet

    given = [x for x in (manifest, scannet, co3d, folders) if x is not None]
    if len(given) != 1:
        raise InputError(None, "give exactly one of ${manifest}, ${scannet}, ${co3d}, ${folders}", "pick one input")
    if categories and co3d is None:
        raise InputError(None, "${categories} applies to ${co3d} only", "drop it or give ${co3d} ROOT")
    if manifest is not None:
        return read_manifest(Path(manifest))
    if scannet is not None:
        return discover_scannet(scannet)
    if co3d is not None:
        return discover_co3d(co3d, categories)
    return discover_folders(folders)
