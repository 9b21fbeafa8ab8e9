"""The builder end to end: engines, resume after SIGKILL, retries, shards, the index and the loader."""

import json
import os
import signal
import subprocess
import time

import pytest

from perfception.dataset import (
    EngineConfig,
    SceneEntry,
    StatusLog,
    StatusRecord,
    build_dataset,
    open_dataset,
    read_manifest,
)
from perfception.dataset.engine import _death, run_logged
from perfception.errors import InputError
from perfception.geometry.readers import SourceConfig
from perfception.learn.segmentation.data import discover, load_entries
from perfception.run.folder import claim
from testkit.data_paths import app_command

from ..conftest import REPO, run_app
from .conftest import tiny_config, tiny_flags


@pytest.fixture(scope="module")
def manifest(room_scene, small_object, tmp_path_factory):
    root = tmp_path_factory.mktemp("captures")
    bad = root / "broken"
    bad.mkdir()
    (bad / "transforms.json").write_text("{not json")
    m = root / "manifest.csv"
    m.write_text(
        f"id,path,kind,label\nroom,{room_scene},scannet,room\ntoy,{small_object},nerf,toy\nbroken,{bad},nerf,toy\n"
    )
    return m


@pytest.fixture(scope="module")
def built(manifest, tmp_path_factory):
    """The manifest built once on the local engine with 2 workers."""
    out = tmp_path_factory.mktemp("ds") / "dataset"
    summary = build_dataset(
        read_manifest(manifest), out, tiny_config(), EngineConfig(workers=2, threads_per_worker=1), show_progress=False
    )
    return out, summary


@pytest.mark.slow
def test_the_local_engine_builds_every_scene_and_records_one_line_each(built):
    out, summary = built
    assert summary.states == {"room": "done", "toy": "done", "broken": "defective"}
    recs = StatusLog(out / "status.jsonl").read()
    assert sorted(r.id for r in recs) == ["broken", "room", "toy"]
    assert "transforms.json" in next(r.reason for r in recs if r.id == "broken")
    for sid in ("room", "toy", "broken"):
        assert (out / "logs" / f"{sid}.log").stat().st_size > 0


@pytest.mark.slow  # builds a small dataset (about 15 s)
def test_the_index_lists_done_scenes_only_and_the_stats_add_up(built):
    out, _ = built
    index = json.loads((out / "dataset.json").read_text())
    assert [s["id"] for s in index["scenes"]] == ["room", "toy"]
    assert index["class_names"] == ["room", "toy"]
    assert index["excluded"]["broken"]["state"] == "defective"
    assert index["versions"]["torch"] and index["build"]["min_psnr"] == 10.0
    stats = json.loads((out / "stats.json").read_text())
    files = sum((out / "scenes" / s / "scene.npz").stat().st_size for s in ("room", "toy"))
    assert stats["all"]["scene_file_bytes"] == files
    assert stats["all"]["compression"] == pytest.approx(1 - files / stats["all"]["source_bytes"])
    assert stats["states"] == {"done": 2, "defective": 1}
    assert "| 2 | all |" in (out / "stats.md").read_text()
    for png in ("psnr.png", "seconds.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # the built dataset
def test_the_loader_reads_a_builder_dataset_and_segmentation_takes_its_labelled_scenes(built):
    out, _ = built
    ds = open_dataset(out)
    assert [s.id for s in ds.scenes] == ["room", "toy"] and ds.class_names == ("room", "toy")
    room, toy = ds.scenes
    assert room.labels_file is not None and toy.labels_file is None and toy.poses_folder is not None
    assert ds.label_index(toy) == 1 and room.metrics["psnr"] > 10
    entries = discover(out)
    assert [(e.kind, e.name, e.location()) for e in entries] == [
        ("fit", n, out / "scenes" / n) for n in ("room", "toy")
    ]
    assert [s.name for s in load_entries(entries)] == ["room"]  # segmentation takes the labelled scenes


@pytest.mark.slow  # the built dataset
def test_a_plain_folder_with_labels_csv_loads_too(built, tmp_path):
    out, _ = built
    for sid in ("room", "toy"):
        (tmp_path / sid).mkdir()
        (tmp_path / sid / "scene.npz").symlink_to(out / "scenes" / sid / "scene.npz")
    (tmp_path / "labels.csv").write_text("scene,label\nroom,indoor\ntoy,object\n")
    ds = open_dataset(tmp_path)
    assert [(s.id, s.label) for s in ds.scenes] == [("room", "indoor"), ("toy", "object")]
    (tmp_path / "labels.csv").write_text("scene,label\nchair,x\n")
    with pytest.raises(InputError, match="line 2: no scene 'chair'"):
        open_dataset(tmp_path)


@pytest.mark.slow
def test_a_rerun_skips_finished_scenes_and_retries_failed_ones_only_when_asked(manifest, tmp_path):
    entries = read_manifest(manifest)[:2]
    claim(tmp_path, "build-dataset")  # an earlier build's folder, whose status says toy failed
    StatusLog(tmp_path / "status.jsonl").append(StatusRecord("toy", "failed", "killed by the OOM killer"))
    cfg, eng = tiny_config(), EngineConfig(workers=1, threads_per_worker=1)
    first = build_dataset(entries, tmp_path, cfg, eng, show_progress=False)
    assert [o.id for o in first.ran] == ["room"] and first.skipped == {"failed": ["toy"]}
    again = build_dataset(entries, tmp_path, cfg, eng, show_progress=False)
    assert again.ran == [] and again.skipped == {"done": ["room"], "failed": ["toy"]}
    retry = build_dataset(entries, tmp_path, cfg, eng, retry_failed=True, show_progress=False)
    assert [o.id for o in retry.ran] == ["toy"] and retry.states == {"room": "done", "toy": "done"}


@pytest.mark.slow
def test_shards_build_disjoint_parts_into_one_dataset(manifest, tmp_path):
    entries = read_manifest(manifest)
    cfg, eng = tiny_config(), EngineConfig(workers=1, threads_per_worker=1)
    one = build_dataset(entries, tmp_path, cfg, eng, shard=(1, 2), show_progress=False)
    assert [o.id for o in one.ran] == ["toy"]
    assert json.loads((tmp_path / "dataset.json").read_text())["pending"] == ["room", "broken"]
    zero = build_dataset(entries, tmp_path, cfg, eng, shard=(0, 2), show_progress=False)
    assert sorted(o.id for o in zero.ran) == ["broken", "room"]
    assert [s.id for s in open_dataset(tmp_path).scenes] == ["room", "toy"]


@pytest.mark.slow
def test_a_scene_id_given_another_capture_is_refused(manifest, tmp_path, small_object):
    build_dataset(read_manifest(manifest)[2:], tmp_path, tiny_config(), EngineConfig(), show_progress=False)
    with pytest.raises(InputError, match="scene broken was built from"):
        build_dataset([SceneEntry("broken", "nerf", SourceConfig(small_object))], tmp_path, tiny_config())


def test_an_error_in_a_job_is_a_failed_outcome_with_its_traceback_in_the_log(small_object, tmp_path, monkeypatch):
    import perfception.dataset.job as job

    def boom(*a, **k):
        raise MemoryError("cannot allocate 80 GB")

    monkeypatch.setattr(job, "build_scene", boom)
    out = run_logged(SceneEntry("toy", "nerf", SourceConfig(small_object)), str(tmp_path), tiny_config(), 1)
    assert out.state == "failed" and out.reason == "MemoryError: cannot allocate 80 GB"
    assert "Traceback" in (tmp_path / "logs" / "toy.log").read_text()
    print("stdout still works")  # the log redirection was undone


def test_a_dead_worker_is_named_by_its_signal():
    assert "SIGKILL" in _death(-signal.SIGKILL) and "out of memory" in _death(-signal.SIGKILL)
    assert "status 3" in _death(3)


def _builder_command(manifest, out, *flags) -> list:
    """apps/build_dataset.py on ``manifest`` into ``out`` with the tiny flags,
    ``flags`` and a checkpoint every 50 steps, as a fresh process runs it."""
    every = ("--fit.checkpoint-every", "50")
    return app_command("build_dataset", "--manifest", manifest, "--out", out, *tiny_flags(), *every, *flags)


def _records(out):
    p = out / "status.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


@pytest.mark.slow
def test_a_builder_killed_mid_fit_resumes_from_the_checkpoint_and_fits_nothing_twice(
    room_scene, small_object, tmp_path
):
    m = tmp_path / "m.csv"
    m.write_text(f"id,path,kind\nroom,{room_scene},scannet\ntoy,{small_object},nerf\n")
    out = tmp_path / "ds"
    # the room first, then the toy: slow the toy's fit down so the kill lands in it
    cmd = _builder_command(m, out, "--workers", "1", "--fit.steps", "200")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    deadline = time.monotonic() + 240
    while proc.poll() is None and time.monotonic() < deadline:
        if any(r["id"] == "room" for r in _records(out)) and (out / "work" / "toy" / "fit" / "checkpoint.pt").exists():
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL, "the build ended before it could be killed"
    time.sleep(0.5)
    assert [r["id"] for r in _records(out)] == ["room"]
    assert not (out / "scenes" / "toy").exists()
    run_app("build_dataset.py", "--manifest", m, "--out", out, *cmd[6:], check=True)
    recs = _records(out)
    assert [(r["id"], r["state"]) for r in recs] == [("room", "done"), ("toy", "done")]
    assert recs[1]["metrics"]["resumed_from"], "the toy's fit started again instead of resuming"
    log = (out / "logs" / "toy.log").read_text()
    assert log.count("fitting from step 0") == 1 and log.count("continuing the fit") == 1
    assert (out / "logs" / "room.log").read_text().count("fitting from step 0") == 1
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ["room", "toy"]  # no half-built folder


@pytest.mark.slow
def test_ctrl_c_stops_the_builder_and_its_workers(small_object, tmp_path):
    import fcntl

    m = tmp_path / "m.csv"
    m.write_text(f"id,path,kind\ntoy,{small_object},nerf\n")
    out = tmp_path / "ds"
    cmd = _builder_command(m, out, "--fit.steps", "100000")
    # A shell without job control starts background commands with SIGINT
    # ignored, and Python keeps an inherited SIG_IGN, so under `make test &`
    # or nohup the builder would rightly not hear Ctrl-C: give it the
    # disposition an interactive terminal gives.
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 240
    while not (out / "work" / "toy" / "fit" / "checkpoint.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "the same command continues the build" in err
    with open(out / "work" / "toy" / ".lock") as f:  # the worker is gone: its lock is free
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    assert _records(out) == [] and json.loads((out / "dataset.json").read_text())["pending"] == ["toy"]


def test_the_app_names_a_bad_manifest_row_and_exits_2(tmp_path):
    m = tmp_path / "m.csv"
    m.write_text("id,path,kind\ns1,nowhere,scannet\n")
    proc = run_app("build_dataset.py", "--manifest", m, "--out", tmp_path / "ds")
    assert proc.returncode == 2
    assert f"{m}: line 2: path" in proc.stderr and "does not exist" in proc.stderr


def test_the_app_refuses_two_inputs(tmp_path):
    proc = run_app("build_dataset.py", "--scannet", tmp_path, "--co3d", tmp_path, "--out", tmp_path / "ds")
    assert proc.returncode == 2 and "exactly one of" in proc.stderr


@pytest.mark.slow
def test_the_ray_engine_builds_the_same_dataset_as_the_local_one(manifest, built, tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (PERFCEPTION_EXTRAS=test,ray scripts/setup.sh)")
    ref, _ = built
    summary = build_dataset(
        read_manifest(manifest),
        tmp_path,
        tiny_config(),
        EngineConfig(engine="ray", workers=2, threads_per_worker=1),
        show_progress=False,
    )
    assert summary.states == {"room": "done", "toy": "done", "broken": "defective"}
    local = {r.id: r.metrics.get("psnr") for r in StatusLog(ref / "status.jsonl").read()}
    ray = {r.id: r.metrics.get("psnr") for r in StatusLog(tmp_path / "status.jsonl").read()}
    assert ray == pytest.approx(local, abs=1e-6)


@pytest.mark.slow  # the built dataset
def test_list_prints_each_scene_and_its_state(manifest, built):
    out, _ = built
    proc = run_app("build_dataset.py", "--manifest", manifest, "--out", out, "--list", check=True)
    rows = [ln.split("\t") for ln in proc.stdout.splitlines()]
    assert [(r[0], r[3]) for r in rows] == [("room", "done"), ("toy", "done"), ("broken", "defective")]
