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
