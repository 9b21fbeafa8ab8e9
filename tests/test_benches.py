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

SMOKE = [
    pytest.param("background_step", marks=pytest.mark.kernel),  # it times the kernel
    pytest.param("fit_step_profile", marks=pytest.mark.data),  # on the kitchen sample
    pytest.param("fit_throughput", marks=[pytest.mark.data, pytest.mark.kernel]),
    "segment_split",
    "train_scale",
]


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
    assert not missing, missing


def test_a_record_is_current_until_a_file_it_ran_changes(tmp_path, monkeypatch):
    report = _report()
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "x.py").write_text("print(1)\n")
    (tmp_path / "bench" / "_common.py").write_text("")
    (tmp_path / "lib.py").write_text("A = 1\n")
    log = tmp_path / "log"
    log.write_text("lib.py\nbench/x.py\n")
    monkeypatch.setattr(report, "REPO", tmp_path)
    rec = {"code": report.code_files("x.py", log)}
    assert sorted(rec["code"]) == ["bench/_common.py", "bench/x.py", "lib.py"]
    assert report.stale_files(rec, tmp_path) == [] and report.freshness(rec) == "current"
    (tmp_path / "lib.py").write_text("A = 2\n")
    assert report.stale_files(rec, tmp_path) == ["lib.py"]
    assert report.freshness(rec) == "stale: `lib.py` changed since"
    (tmp_path / "bench" / "x.py").unlink()
    assert report.stale_files(rec, tmp_path) == ["bench/x.py", "lib.py"]
    assert report.freshness({}).startswith("stale: recorded before")


def test_a_process_under_the_code_log_names_the_repository_files_it_ran(tmp_path):
    log = tmp_path / "log"
    code = "import perfception.geometry.camera, perfception.io"
    env = {**__import__("os").environ, "PERFCEPTION_CODE_LOG": str(log), "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=tmp_path)
    names = set(log.read_text().split())
    assert {"perfception/__init__.py", "perfception/geometry/camera.py", "perfception/io.py"} <= names
    assert not any(n.startswith(("/", "..")) for n in names)  # the repository's files only, relative


def test_verdicts_are_welchs_test_at_p_below_0_05():
    import numpy as np
    from scipy import stats

    sys.path.insert(0, str(REPO / "bench"))
    from _common import verdict, welch

    rng = np.random.default_rng(0)
    a, b = rng.normal(0.30, 0.05, 5), rng.normal(0.36, 0.02, 5)
    w = welch(a.mean(), a.std(ddof=1), b.mean(), b.std(ddof=1), 5)
    ref = stats.ttest_ind(b, a, equal_var=False)
    assert w["t"] == pytest.approx(ref.statistic) and w["p"] == pytest.approx(ref.pvalue)
    va, vb = a.var(ddof=1) / 5, b.var(ddof=1) / 5
    assert w["dof"] == pytest.approx((va + vb) ** 2 / (va**2 / 4 + vb**2 / 4))
    assert verdict(0.287, 0.05, 0.40, 0.05, 3).startswith("not shown")  # twice the standard error, p = 0.050
    assert verdict(0.30, 0.02, 0.40, 0.02, 5).startswith("yes")
    assert verdict(0.40, 0.02, 0.30, 0.02, 5).startswith("no, it is lower")


def test_a_repeated_figure_is_shown_with_its_range_and_one_kept_beside_it_too():
    report = _report()
    fig = report.Figure("r", "a.ratio", "x")
    assert fig.text({"a": {"ratio": {"median": 1.5, "range": [1.25, 1.875]}}}) == "1.50x (range 1.25-1.88)"
    beside = report.Figure("t", "a.s", "s", "{:.1f}", range_path="a.s_range")
    assert beside.text({"a": {"s": 8.28, "s_range": [4.9, 9.2]}}) == "8.3 s (range 4.9-9.2)"
    assert report.Figure("n", "a.n", "", "{:d}").text({"a": {"n": 3}}) == "3"


def test_interleaved_timing_takes_turns_and_ratios_pair_rounds(monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_timing", REPO / "bench" / "_timing.py")
    timing = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(timing)
    calls, clock = [], iter(range(1000))
    monkeypatch.setattr(timing.time, "perf_counter", lambda: float(next(clock)))
    times = timing.interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, 3, warmup=1)
    assert calls == ["a", "b"] * 4  # turns, the warm-up round first
    assert times == {"a": [1.0] * 3, "b": [1.0] * 3}
    got = timing.ratio_spread({"a": [2.0, 4.0, 3.0], "b": [1.0, 1.0, 2.0]}, "a", "b")
    assert got == {"median": 2.0, "range": [1.5, 4.0]}


def test_the_code_log_never_fails_a_process_under_a_file_size_limit(tmp_path):
    """A bad-input case runs under ``ulimit -f``; with the bench's code log
    already past that size, the process must still end as it would without it."""
    import os
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (65536, resource.RLIM_INFINITY))

    log = tmp_path / "code.log"
    log.write_text("bench/x.py\n" * 8000)  # 88 KB: past the limit
    run = lambda **kw: subprocess.run(
        [sys.executable, "-c", "import perfception"],
        env={**os.environ, "PERFCEPTION_CODE_LOG": str(log)},
        capture_output=True,
        text=True,
        cwd=REPO,
        **kw,
    )
    limited = run(preexec_fn=limit)
    assert limited.returncode == 0 and "Traceback" not in limited.stderr, limited.stderr
    assert "perfception/__init__.py" not in log.read_text()  # nothing could be written
    assert run().returncode == 0 and "perfception/__init__.py" in log.read_text()  # without a limit it logs
