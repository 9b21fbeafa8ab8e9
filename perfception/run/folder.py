"""Output folders: which ones are ours, and how one is claimed or replaced.

The rule every program follows:

* An output folder is *ours* when it holds the marker file
  :data:`MARKER` (JSON: the program and version that made it), which is
  written before anything else goes in. It is reused (resumed, replaced)
  only by the program that made it: a capture that ``make_synthetic`` wrote
  is ours too, but ``render --out`` may not write over its ``transforms.json``.
* An output that does not exist, or an empty folder, is claimed (created,
  marker first). A folder that is ours is reused (resumed, replaced). Any
  other existing folder is refused, never emptied: ``X: holds files that
  perfception did not write``. A file where the folder should be is refused.
* An output is never an input, inside one, or a folder that holds one: a
  replaced output would take the input with it.
* Paths are taken as the user means them: ``~`` expanded, relative to the
  current folder, and a symbolic link followed (the output goes where the
  link points; the link stays).

:func:`claim` is for programs that write into their folder as they go (a fit,
a training run, a dataset); :func:`atomic_folder` for those that write a
whole folder at once: it is built beside the target and renamed into place,
so it is complete or as it was before.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import DiskFullError, InputError, PathLike
from ..io import fsync_folder, write_json_atomic

#: the file that makes a folder ours
MARKER = ".perfception.json"

_NOT_OURS_FIX = "choose another folder, or empty it (perfception never deletes files it did not write)"


def resolve(path: PathLike) -> Path:
    """``path`` as an absolute path with ``~`` expanded and symbolic links followed."""
    return Path(os.path.realpath(os.path.abspath(os.path.expanduser(os.fspath(path)))))


def is_ours(folder: PathLike) -> bool:
    """True when ``folder`` holds our marker."""
    return (Path(folder) / MARKER).is_file()


def marker_program(folder: PathLike) -> str | None:
    """The program whose marker ``folder`` holds (``"?"`` for an unreadable
    marker), or None without one."""
    import json

    path = Path(folder) / MARKER
    if not path.is_file():
        return None
    try:
        return str(json.loads(path.read_text())["program"])
    except (OSError, ValueError, KeyError, TypeError):
        return "?"


def write_marker(folder: Path, program: str) -> None:
    """Mark ``folder`` as ours (the first file written into it)."""
    from .. import __version__

    write_json_atomic(
        folder / MARKER,
        {"perfception": __version__, "program": program, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")},
    )


def check_apart(out: PathLike, inputs: Iterable[PathLike | None]) -> None:
    """Refuse an output that is one of ``inputs``, lies inside one, or holds one."""
    target = resolve(out)
    for given in inputs:
        if given is None:
            continue
        src = resolve(given)
        if src == target:
            raise InputError(out, "is the input as well as the output", "write the output to another folder")
        if src in target.parents:
            raise InputError(out, f"lies inside the input {given}", "write the output outside the input")
        if target in src.parents:
            raise InputError(
                out, f"holds the input {given}", "write the output to a folder that does not contain the input"
            )


def _check_existing(out: PathLike, target: Path, program: str) -> bool:
    """True when ``target`` exists (and is empty, or ``program``'s); refuses anything else."""
    if not os.path.lexists(target):
        return False
    if not target.is_dir():
        raise InputError(out, "is a file, not a folder", "give a folder for the output")
    maker = marker_program(target)
    if maker is None and any(target.iterdir()):
        raise InputError(out, "holds files that perfception did not write", _NOT_OURS_FIX)
    if maker is not None and maker != program:
        raise InputError(
            out,
            f"holds the output of perfception {maker}, which {program} may not write over",
            f"give {program} another output folder",
        )
    return True


def claim(out: PathLike, program: str, inputs: Iterable[PathLike | None] = ()) -> Path:
    """Make ``out`` an output folder of ours and return it resolved (see the
    module docstring): created with the marker when absent or empty, reused
    when ours, refused otherwise."""
    check_apart(out, inputs)
    target = resolve(out)
    existed = _check_existing(out, target, program)
    try:
        target.mkdir(parents=True, exist_ok=True)
        if not is_ours(target):
            write_marker(target, program)
    except PermissionError as e:
        raise InputError(out, f"cannot be written ({e.strerror})", "choose a folder you may write to") from None
    if not existed:
        fsync_folder(target.parent)
    return target


def file_is_ours(path: PathLike) -> bool:
    """True for a file perfception wrote: a JSON object with a
    ``"perfception"`` key, or an ``.npz`` whose ``format`` names a perfception
    format. (Other files cannot be told apart, so they are never ours.)"""
    import json
    import zipfile

    path = Path(path)
    try:
        if path.suffix == ".json":
            return "perfception" in json.loads(path.read_text())
        if path.suffix == ".npz":
            with zipfile.ZipFile(path) as z, z.open("format.npy") as f:
                return b"perfception" in f.read(4096)
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile):
        return False
    return False


def claim_file(out: PathLike, inputs: Iterable[PathLike | None] = ()) -> Path:
    """An output file (a metrics JSON, a labels file), resolved: never an input,
    and an existing file is replaced only when it is ours (:func:`file_is_ours`,
    or it lies in a folder of ours); its folder is created if needed. Files of ours say so: JSON outputs carry a
    ``"perfception"`` key (see :func:`stamp`), ``.npz`` outputs a format."""
    check_apart(out, inputs)
    target = resolve(out)
    ours = file_is_ours(target) or is_ours(target.parent)
    if os.path.lexists(target) and (not target.is_file() or not ours):
        raise InputError(out, "is a file (or folder) that perfception did not write", _NOT_OURS_FIX.replace("empty it", "delete it"))  # fmt: skip
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except PermissionError as e:
        raise InputError(out, f"cannot be written ({e.strerror})", "choose a folder you may write to") from None
    return target


def stamp(data: dict, program: str) -> dict:
    """``data`` with the ``"perfception"`` key that marks a JSON output as ours."""
    from .. import __version__

    return {"perfception": {"version": __version__, "program": program}, **data}


def check_replaceable(out: PathLike, program: str, inputs: Iterable[PathLike | None] = ()) -> Path:
    """The checks of :func:`atomic_folder`, without writing anything: call it
    before long work, so that a refused output is said at once. Returns
    ``out`` resolved."""
    check_apart(out, inputs)
    target = resolve(out)
    existed = _check_existing(out, target, program)
    cwd = resolve(".")
    if existed and (cwd == target or target in cwd.parents):
        raise InputError(
            out,
            "is the current folder (or holds it), which an output that is replaced whole cannot be",
            "give another output folder, or run from outside this one",
        )
    return target


@contextmanager
def atomic_folder(out: PathLike, program: str, inputs: Iterable[PathLike | None] = ()) -> Iterator[Path]:
    """Yield a temporary folder (already marked ours) that replaces ``out``
    when the block succeeds; on an exception it is removed and ``out`` is left
    exactly as it was. ``out`` must be absent, empty or ours; it may not be
    the current folder (or hold it): replacing that would leave the shell in
    a deleted folder."""
    target = check_replaceable(out, program, inputs)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    except PermissionError as e:
        raise InputError(out, f"cannot be written ({e.strerror})", "choose a folder you may write to") from None
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; results should not be
    try:
        write_marker(tmp, program)
        yield tmp
        replace_folder(tmp, target)
    except DiskFullError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DiskFullError(target / e.path.relative_to(tmp) if e.path.is_relative_to(tmp) else e.path) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def replace_folder(new: Path, target: Path) -> None:
    """Rename ``new`` onto ``target`` (absent, empty or ours); an old
    ``target`` is moved aside first and removed after."""
    if os.path.lexists(target):
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
        old.rmdir()
        target.rename(old)
        new.rename(target)
        fsync_folder(target.parent)
        shutil.rmtree(old, ignore_errors=True)
    else:
        new.rename(target)
        fsync_folder(target.parent)


def stale_temporaries(target: PathLike) -> list[Path]:
    """The temporary folders :func:`atomic_folder` left beside ``target``
    when it was killed: exactly ``.<name>.XXXXXXXX.tmp`` / ``.old`` (mkdtemp's
    eight random characters), and marked ours; never another name's
    (``chair`` does not match ``.chair.2.…``). Remove them only while holding
    a lock on ``target``'s work (another process may be filling one)."""
    # (an .old folder is the replaced folder, renamed aside: its marker is the program's)
    target = resolve(target)
    pattern = re.compile(rf"\.{re.escape(target.name)}\.[A-Za-z0-9_]{{8}}\.(tmp|old)")
    if not target.parent.is_dir():
        return []
    return [p for p in target.parent.iterdir() if pattern.fullmatch(p.name) and p.is_dir() and is_ours(p)]
