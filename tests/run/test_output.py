"""The second hardening round's run layer: the record of files written, links
never followed, one writer per folder, half-written folders refused."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from perfception.errors import DiskFullError, InputError
from perfception.io import append_file, copy_file, make_folder, remove_file, savez_atomic, write_text_atomic
from perfception.run import output
from perfception.run.folder import atomic_folder, claim, finish, remove_ours
from perfception.run.job import RunFolder

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _released():
    yield
    output.release_all(complete=False)


def test_every_write_is_recorded_with_its_size_and_removal_forgets_it(tmp_path):
    out = claim(tmp_path / "out", "render")
    write_text_atomic(out / "a.txt", "hello")
    savez_atomic(out / "sub" / "b.npz" if make_folder(out / "sub") else None, x=np.arange(3))
    with append_file(out / "log.jsonl") as f:
        f.write("{}\n")
    files = output.read_marker(out)["files"]
    assert files["a.txt"] == 5 and files["sub/b.npz"] == (out / "sub" / "b.npz").stat().st_size
    assert files["log.jsonl"] == output.APPEND
    assert output.read_marker(out)["state"] == "writing"
    remove_file(out / "a.txt")
    assert "a.txt" not in output.read_marker(out)["files"] and not (out / "a.txt").exists()
    finish(out)
    assert output.read_marker(out)["state"] == "complete"


def test_a_file_the_record_does_not_list_is_never_replaced_or_removed(tmp_path):
    out = claim(tmp_path / "out", "render")
    (out / "mine.png").write_bytes(b"user's own")
    with pytest.raises(InputError, match=r"mine\.png: was not written by perfception"):
        write_text_atomic(out / "mine.png", "ours")
    with pytest.raises(InputError, match=r"mine\.png: was not written by perfception"):
        remove_file(out / "mine.png")
    write_text_atomic(out / "ours.png", "ours")
    (out / "ours.png").write_text("edited by the user")  # another size
    with pytest.raises(InputError, match=r"has changed since perfception wrote it \(4 bytes then, 18 now\)"):
        write_text_atomic(out / "ours.png", "ours again")
    assert (out / "mine.png").read_bytes() == b"user's own" and (out / "ours.png").read_text() == "edited by the user"


def test_a_folder_replaced_whole_keeps_a_users_file_by_refusing(tmp_path):
    target = tmp_path / "conv"
    with atomic_folder(target, "convert") as tmp:
        write_text_atomic(tmp / "scene.npz", "v1")
    assert output.read_marker(target)["files"] == {"scene.npz": 2}
    (target / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"notes\.txt: was not written by perfception.*would delete it"):
        with atomic_folder(target, "convert") as tmp:
            write_text_atomic(tmp / "scene.npz", "v2")
    assert (target / "notes.txt").read_text() == "mine" and (target / "scene.npz").read_text() == "v1"
    (target / "notes.txt").unlink()
    with atomic_folder(target, "convert") as tmp:
        write_text_atomic(tmp / "scene.npz", "v2")
    assert (target / "scene.npz").read_text() == "v2"
    # a file added while the new folder was being built is found at the swap, not lost
    with pytest.raises(InputError, match=r"late\.txt"):
        with atomic_folder(target, "convert") as tmp:
            (target / "late.txt").write_text("added meanwhile")
            write_text_atomic(tmp / "scene.npz", "v3")
    assert (target / "late.txt").read_text() == "added meanwhile" and (target / "scene.npz").read_text() == "v2"


def test_a_new_run_removes_only_the_earlier_runs_own_results(tmp_path):
    folder = RunFolder(claim(tmp_path / "fit", "fit"), "perfception-checkpoint", "fit")
    make_folder(folder.path / "renders")
    write_text_atomic(folder.path / "renders" / "test_0.png", "strip")
    (folder.path / "renders" / "my_notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"my_notes\.txt: was not written"):
        folder.forget_results(("renders",))
    assert (folder.path / "renders" / "test_0.png").exists()  # refused before anything went
    (folder.path / "renders" / "my_notes.txt").unlink()
    folder.forget_results(("renders",))
    assert not (folder.path / "renders").exists()
    # a cleanup that may leave what is not ours takes only what is
    make_folder(folder.path / "work")
    write_text_atomic(folder.path / "work" / "ours.txt", "x")
    (folder.path / "work" / "theirs.txt").write_text("y")
    assert remove_ours(folder.path / "work", leave_others=True) == [folder.path / "work" / "theirs.txt"]
    assert not (folder.path / "work" / "ours.txt").exists() and (folder.path / "work" / "theirs.txt").exists()


def test_no_file_or_folder_is_written_through_a_link(tmp_path):
    user = tmp_path / "thesis"
    user.mkdir()
    (user / "figure.png").write_text("years of work")
    out = claim(tmp_path / "out", "export")
    (out / "strips").symlink_to(user)
    with pytest.raises(InputError, match=r"strips: is a symbolic link to .*thesis, outside the output folder"):
        copy_file(tmp_path / "thesis" / "figure.png", out / "strips" / "figure.png")
    with pytest.raises(InputError, match=r"strips: is a symbolic link"):
        make_folder(out / "strips")
    with pytest.raises(InputError, match=r"strips: is a symbolic link"):
        make_folder(out / "strips" / "deeper")
    (out / "index.html").symlink_to(user / "figure.png")
    with pytest.raises(InputError, match=r"index\.html: is a symbolic link \(to .*figure\.png\)"):
        write_text_atomic(out / "index.html", "<html>")
    with pytest.raises(InputError, match=r"log\.jsonl: is a symbolic link"):
        (out / "log.jsonl").symlink_to(user / "figure.png")
        with append_file(out / "log.jsonl") as f:
            f.write("x")
    assert (user / "figure.png").read_text() == "years of work" and sorted(os.listdir(user)) == ["figure.png"]
    # the output folder itself may be a link: the output goes where it points
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere")
    real = claim(tmp_path / "link", "render")
    write_text_atomic(real / "a.txt", "ok")
    assert (tmp_path / "elsewhere" / "a.txt").read_text() == "ok"


HOLD = """
import os, sys, time
from pathlib import Path
from perfception.io import write_text_atomic
from perfception.run.folder import claim
out = claim(sys.argv[1], "fit")
write_text_atomic(out / "checkpoint.pt", "half")
Path(sys.argv[2]).write_text(str(os.getpid()))
time.sleep(60)
"""


def _holder(folder: Path, ready: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder), str(ready)], cwd=REPO)
    deadline = time.monotonic() + 60
    while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert ready.exists(), "the holder did not start"
    return proc


def test_one_writer_per_folder_and_a_killed_writer_leaves_it_half_written(tmp_path):
    folder = tmp_path / "fit"
    proc = _holder(folder, tmp_path / "ready")
    try:
        with pytest.raises(InputError, match=rf"fit: is being written by perfception fit \(process {proc.pid}\)"):
            claim(folder, "fit")
        with pytest.raises(InputError, match=r"is being written by perfception fit"):
            with atomic_folder(folder, "fit"):
                pass
        with pytest.raises(
            InputError,
            match=r"checkpoint\.pt: is in a folder that perfception fit \(process \d+\) is writing right now",
        ):
            output.require_complete(folder / "checkpoint.pt")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # the kernel dropped the dead writer's lock; what it left is half-written
    with pytest.raises(InputError, match=r"perfception fit left half-written .* run fit again to finish it"):
        output.require_complete(folder / "checkpoint.pt")
    out = claim(folder, "fit")  # the next run may take the folder over (and finish it)
    write_text_atomic(out / "checkpoint.pt", "done")
    finish(out)
    output.require_complete(folder / "checkpoint.pt")


@pytest.mark.slow  # a fresh interpreter under a file-size limit
def test_a_file_size_limit_is_reported_like_a_full_disk(tmp_path):
    code = textwrap.dedent(f"""
        import resource, sys
        import torch
        from perfception.errors import DiskFullError
        from perfception.io import write_bytes_atomic
        from perfception.run.state import save_state
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.RLIM_INFINITY))
        for write in (lambda: write_bytes_atomic({str(tmp_path / "a.bin")!r}, bytes(10000)),
                      lambda: save_state({str(tmp_path / "c.pt")!r}, {{"x": torch.zeros(10000)}}, "f")):
            try:
                write()
            except DiskFullError as e:
                print(e.limit, e)
    """)
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    lines = run.stdout.splitlines()
    assert run.returncode == 0, run.stderr
    assert len(lines) == 2 and all(ln.startswith("4096 ") and "file-size limit of 4,096 bytes" in ln for ln in lines)
    assert not list(tmp_path.iterdir())  # no temporary file left behind
    assert DiskFullError(tmp_path / "x", limit=10).limit == 10
