"""The programs on folders a person shares with them, as the second hardening
round found them: a second fit on a running one's folder, a killed
re-export, a user's file in one of our folders (the bad-input catalogue has
a case of each class for each program family; these run real processes)."""

import json
import os
import signal
import subprocess
import time

import pytest

from perfception.run import output
from testkit.data_paths import app_command
from tests.conftest import REPO, run_app


def _wait_for(cond, proc, timeout=240.0):
    deadline = time.monotonic() + timeout
    while not cond() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert cond(), "the run ended before the moment it was to be caught at"


@pytest.mark.slow
def test_a_second_fit_on_a_running_fits_folder_is_refused_naming_the_first(object_scene, tmp_path):
    out = tmp_path / "fit"
    flags = "--steps 4000 --resolution 24 --batch-size 256 --checkpoint-every 5 --quiet".split()
    cmd = app_command("fit", object_scene, "--out", out, *flags)
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        _wait_for(lambda: (out / "checkpoint.pt").exists(), first)
        before = (out / "checkpoint.pt").stat().st_mtime_ns
        second = run_app("fit.py", *cmd[2:], "--resume")
        assert second.returncode == 2
        errors = [ln for ln in second.stderr.splitlines() if "error:" in ln]
        assert len(errors) == 1 and f"is being written by perfception fit (process {first.pid})" in errors[0], (
            second.stderr
        )
        assert first.poll() is None  # the first run goes on, its checkpoint its own
        assert (out / "checkpoint.pt").stat().st_mtime_ns >= before
    finally:
        first.kill()
        first.wait()
    # once the first is gone (killed: the kernel drops its lock) the folder resumes
    again = run_app("fit.py", *cmd[2:])
    assert (
        again.returncode == 2 and "a previous fit's checkpoint is in the output folder" in again.stderr
    )  # no lock now


@pytest.mark.slow
def test_a_killed_re_export_is_never_taken_for_a_finished_one(object_scene, tmp_path):
    fit = tmp_path / "fit"
    flags = "--steps 20 --resolution 24 --batch-size 256 --quiet".split()
    run_app("fit.py", object_scene, "--out", fit, *flags, check=True)
    out = tmp_path / "report"
    args = [str(fit / "scene.npz"), "--out", str(out), "--what", "points,views,report", "--quiet"]
    run_app("export.py", *args, check=True)
    assert (out / "index.html").is_file() and output.read_marker(out)["state"] == "complete"
    proc = subprocess.Popen(
        app_command("export", *args),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    _wait_for(lambda: not (out / "index.html").exists(), proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # the last run's page is gone and the folder says it is half-written
    assert not (out / "index.html").exists() and output.read_marker(out)["state"] == "writing"
    render = run_app("render.py", out / "points.ply", "--out", tmp_path / "r")  # any reader of a file in it
    assert (
        render.returncode == 2
        and "points.ply: is in a folder that perfception export left half-written" in render.stderr
    )
    run_app("export.py", *args, check=True)
    assert (out / "index.html").is_file() and output.read_marker(out)["state"] == "complete"
    files = output.read_marker(out)["files"]
    assert files["index.html"] == (out / "index.html").stat().st_size and "points.ply" in files


def test_a_users_file_in_a_fit_folder_survives_every_rerun(object_scene, tmp_path):
    fit = tmp_path / "fit"
    opts = ["--steps", "10", "--resolution", "16", "--batch-size", "256", "--quiet"]
    run_app("fit.py", object_scene, "--out", fit, *opts, check=True)
    (fit / "notes.txt").write_text("what I tried")
    again = run_app("fit.py", object_scene, "--out", fit, *opts, "--resume")
    assert again.returncode == 0  # finished: nothing to run, nothing touched
    other = run_app("fit.py", object_scene, "--out", fit, *opts[:1], "12", *opts[2:])
    assert other.returncode == 2 and "other options" in other.stderr
    assert (fit / "notes.txt").read_text() == "what I tried"
    assert "notes.txt" not in json.loads((fit / ".perfception.json").read_text())["files"]
