"""Atomic writes: a fresh temporary file (never a predictable name), the
target replaced whole or not at all, a full disk in one line."""

import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from perfception.errors import DiskFullError
from perfception.io import json_text, read_npz, savez_atomic, write_json_atomic

from .conftest import REPO


def test_a_link_planted_at_the_old_predictable_temporary_name_redirects_nothing(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    target = tmp_path / "metrics.json"
    # the name the writer once used: .<name>.<pid>.tmp
    (tmp_path / f".metrics.json.{os.getpid()}.tmp").symlink_to(victim)
    write_json_atomic(target, {"psnr": 30.0})
    assert victim.read_text() == "precious"
    assert json.loads(target.read_text()) == {"psnr": 30.0} and not target.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        f".metrics.json.{os.getpid()}.tmp",
        "metrics.json",
        "victim.txt",
    ]


def test_a_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "config.json"
    target.write_text("old")
    with pytest.raises(ValueError, match=r"metrics\.per_view\[1\]\.psnr is not a finite number"):
        write_json_atomic(target, {"metrics": {"per_view": [{"psnr": 1.0}, {"psnr": float("nan")}]}})
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["config.json"]


def test_json_is_strict():
    assert json_text({"a": np.float32(1.5), "b": np.arange(2), "c": np.bool_(True)}, indent=None) == (
        '{"a": 1.5, "b": [0, 1], "c": true}'
    )
    with pytest.raises(ValueError, match="x is not a finite number"):
        json_text({"x": float("inf")})


def test_read_npz_checks_headers_before_decompressing(tmp_path):
    savez_atomic(tmp_path / "ok.npz", format=np.array("perfception-test"), format_version=np.array(1), a=np.arange(3))
    assert read_npz(tmp_path / "ok.npz", "test file", "fix", "perfception-test", (1,), ("a",))["a"].tolist() == [
        0,
        1,
        2,
    ]
    from perfception.errors import InputError

    with pytest.raises(InputError, match="version 1; this perfception reads version 2"):
        read_npz(tmp_path / "ok.npz", "test file", "fix", "perfception-test", (2,))
    with pytest.raises(InputError, match="lacks b"):
        read_npz(tmp_path / "ok.npz", "test file", "fix", required=("b",))
    np.savez(tmp_path / "obj.npz", a=np.array([{"x": 1}], dtype=object))
    with pytest.raises(InputError, match="holds Python objects"):
        read_npz(tmp_path / "obj.npz", "test file", "fix")


def test_disk_full_error_names_the_file_system_and_the_file(tmp_path):
    e = DiskFullError(tmp_path / "scene.npz")
    assert str(e).startswith("no space left on ") and f"writing {tmp_path / 'scene.npz'}; nothing was replaced" in str(
        e
    )


FULL_DISK = textwrap.dedent(
    """
    import json, subprocess, sys
    import numpy as np, torch
    from pathlib import Path
    from perfception.errors import DiskFullError
    from perfception.io import savez_atomic, write_json_atomic
    from perfception.run.state import save_state
    disk, repo = Path(sys.argv[1]), sys.argv[2]
    out = {}
    (disk / "metrics.json").write_text("old")
    def refused(write):
        try:
            write()
        except DiskFullError as e:
            return str(e)
        return None
    out["json"] = refused(lambda: write_json_atomic(disk / "metrics.json", {"x": list(range(200000))}))
    out["npz"] = refused(lambda: savez_atomic(disk / "scene.npz", compressed=False, a=np.zeros(10**6)))
    out["state"] = refused(lambda: save_state(disk / "checkpoint.pt", {"a": torch.zeros(10**6)}, "test"))
    out["old"] = (disk / "metrics.json").read_text()
    app = [sys.executable, repo + "/apps/make_synthetic.py", "object", "--out", str(disk / "obj")]
    first = subprocess.run(app + ["--views", "2", "--size", "8x8"], capture_output=True, text=True)
    big = subprocess.run(app + ["--views", "60", "--size", "96x96"], capture_output=True, text=True)
    out["app"] = [first.returncode, big.returncode, big.stderr.strip().splitlines()[-1:]]
    out["kept"] = sorted(p.name for p in (disk / "obj").iterdir())
    out["left"] = sorted(p.name for p in disk.iterdir())
    print(json.dumps(out))
    """
)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("unshare") is None, reason="no unshare(1) here to mount a small file system")
def test_a_full_disk_is_one_line_exit_1_and_the_old_files_survive(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    script = tmp_path / "full.py"
    script.write_text(FULL_DISK)
    shell = f"mount -t tmpfs -o size=512k tmpfs {disk} && {sys.executable} {script} {disk} {REPO}"
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", shell], capture_output=True, text=True, timeout=300)
    if proc.returncode != 0 and "mount" in proc.stderr:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    for kind in ("json", "npz", "state"):
        assert (
            got[kind]
            and got[kind].startswith("no space left on tmpfs (mounted at ")
            and got[kind].endswith("; nothing was replaced")
        ), got
    assert got["old"] == "old"
    first, big, lines = got["app"]
    assert first == 0 and big == 1 and lines[0].startswith("error: no space left on tmpfs"), got
    assert "transforms.json" in got["kept"]  # the first run's capture is still there, whole
    assert got["left"] == ["metrics.json", "obj"]  # no temporary file or folder left behind
