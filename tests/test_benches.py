"""Every benchmark with a ``--smoke`` size runs it, and its JSON holds every
figure ``bench/report.py`` reads from it: a renamed option, a moved helper
or a renamed key breaks the suite, not the next measurement."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import pytest

from testkit.data_paths import REPO

SMOKE = ["segment_split", "train_scale"]


def _report():
    spec = importlib.util.spec_from_file_location("bench_report", REPO / "bench" / "report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # each starts its programs in fresh processes
@pytest.mark.parametrize("name", SMOKE)
def test_the_bench_runs_at_its_smoke_size_with_every_figure_the_report_reads(name):
    report = _report()
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / f"{name}.py"), "--smoke", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout[proc.stdout.index("{") :])
    bench = report.BENCHES[name]
    missing = [f.path for f in bench.figures if report.lookup(result, f.path) is None]
    assert bench.figures and not missing, missing
