"""Shared fixtures: where the real samples are, and small generated scenes.

Real samples live in ``../shared/data`` beside the repository (set
``PERFCEPTION_SHARED_DATA`` to move it); the label-fusion frames are also
bundled in ``samples/``. Generated scenes are built once per test session.
"""

from __future__ import annotations

import functools
import inspect
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from testkit.data_paths import KITCHEN, LABELFUSION, LEGO, REPO, SHARED_DATA, app_command  # noqa: F401  (the tests import them from here)
from testkit.in_process import run_in_process

needs_kitchen = pytest.mark.skipif(not KITCHEN.is_dir(), reason=f"the 7-Scenes kitchen sample is not at {KITCHEN}")
needs_lego = pytest.mark.skipif(not LEGO.is_dir(), reason=f"the lego sample is not at {LEGO}")

#: the backends every fused op runs on; "kernel" carries the ``kernel`` marker
BACKENDS = ("torch", pytest.param("kernel", marks=pytest.mark.kernel))
#: names whose use in a test (its source, or its module's imports) means it reads ../shared
SHARED_NAMES = re.compile(
    r"\b(KITCHEN|LEGO|FOX|SHARED_DATA|needs_kitchen|needs_lego|import_svox2|perfception_oracle)\b"
)
#: fixtures that read ../shared
SHARED_FIXTURES = {"svox2"}


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    """Each backend a fused op has: ``"torch"`` (everywhere) and ``"kernel"``
    (the C++ kernel, skipped where it cannot be built)."""
    return request.param


def _kernel_for_test(item):
    """The compiled kernel a test's package needs (the sparse convolution's
    under tests/learn, the Plenoxel kernel elsewhere)."""
    if "learn" in Path(item.path).relative_to(REPO / "tests").parts[:1]:
        from perfception.learn.sparse._kernel import load_kernel
    else:
        from perfception.radiance._kernel import load_kernel
    return load_kernel()


def _reads_shared_data(item) -> bool:
    if SHARED_FIXTURES & set(getattr(item, "fixturenames", ())):
        return True
    function = getattr(item, "function", None)
    try:
        source = inspect.getsource(function) if function else ""
    except (OSError, TypeError):
        source = ""
    module = getattr(item, "module", None)
    imports = _module_imports(module.__file__) if module is not None and module.__file__ else ""
    return bool(SHARED_NAMES.search(source) or SHARED_NAMES.search(imports))


@functools.cache
def _module_imports(path: str) -> str:
    """A test module's top-level import lines (read once per module, not once per test)."""
    return "\n".join(line for line in Path(path).read_text().splitlines() if line.startswith(("from ", "import ")))


def pytest_collection_modifyitems(config, items):
    """``data`` on every test that reads ../shared (found from its source,
    so the marker cannot be forgotten); ``kernel`` comes from the tests."""
    for item in items:
        if _reads_shared_data(item):
            item.add_marker(pytest.mark.data)


def pytest_runtest_setup(item):
    """A ``kernel`` test is skipped where its kernel cannot be built."""
    if item.get_closest_marker("kernel") is not None and _kernel_for_test(item) is None:
        pytest.skip("the C++ kernel could not be built here (no compiler)")


def fit_app(capture, out: Path, *args) -> Path:
    """``apps/fit.py`` on ``capture`` into ``out`` with ``args``: it must
    succeed and print its held-out PSNR."""
    proc = run_app("fit.py", capture, "--out", out, *args, check=True)
    assert "held-out PSNR" in proc.stdout
    return out


def run_app(
    script: str, *args, check: bool = False, timeout: float = 600, in_process: bool = True
) -> subprocess.CompletedProcess:
    """Run ``apps/<script>`` from the repository root: in this process (see
    :mod:`testkit.in_process`; ``timeout`` does not apply), or with
    ``in_process=False`` in a fresh interpreter, as a user would."""
    argv = [str(a) for a in args]
    if in_process:
        run = run_in_process(script.removesuffix(".py"), argv, REPO)
        proc = subprocess.CompletedProcess([script, *argv], run.returncode, run.stdout, run.stderr)
    else:
        proc = subprocess.run(
            app_command(script, *argv),
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=REPO,
        )
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def kill_when(path: Path, cmd: list, timeout: float = 240.0) -> None:
    """Start ``cmd``, SIGKILL it as soon as ``path`` exists (a crash, no clean-up)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    deadline = time.monotonic() + timeout
    while not path.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL, "the run ended before it could be killed"


@pytest.fixture(scope="session")
def room_scene(tmp_path_factory) -> Path:
    """A small generated room in the ScanNet export layout (24 frames, 96x72)."""
    from perfception.geometry.synthetic import RoomConfig, generate_room

    return generate_room(
        tmp_path_factory.mktemp("room") / "scene",
        RoomConfig(seed=3, furniture=5, spacing=0.05),
        frames=24,
        width=96,
        height=72,
    )


@pytest.fixture(scope="session")
def object_scene(tmp_path_factory) -> Path:
    """A small generated object-centric scene in the NeRF layout (20 views, 64x64)."""
    from perfception.geometry.synthetic import ObjectConfig, generate_object

    return generate_object(
        tmp_path_factory.mktemp("object") / "scene", ObjectConfig(seed=1), views=20, width=64, height=64
    )


@pytest.fixture(scope="session")
def jittered_object(object_scene, tmp_path_factory) -> Path:
    """:func:`object_scene` with every camera turned by 1.5 degrees about a
    random axis through its centre (poses to be aligned)."""
    import json

    import numpy as np
    from scipy.spatial.transform import Rotation

    out = tmp_path_factory.mktemp("jittered")
    for name in ("images", "depth"):
        (out / name).symlink_to(object_scene / name)
    meta = json.loads((object_scene / "transforms.json").read_text())
    rng = np.random.default_rng(4)
    for f in meta["frames"]:
        axis = rng.normal(size=3)
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec(np.radians(1.5) * axis / np.linalg.norm(axis)).as_matrix()
        f["transform_matrix"] = (np.array(f["transform_matrix"]) @ turn).tolist()
    (out / "transforms.json").write_text(json.dumps(meta))
    return out
