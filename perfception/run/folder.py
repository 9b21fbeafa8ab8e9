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
  link points; the link stays). Below the output folder no link is ever
  followed (:mod:`.output`).
* The marker records every file perfception wrote in the folder, with its
  size; only those are replaced or removed (a user's file added to one of
  our folders stays, and a run that would replace it is refused naming it),
  and one program at a time writes a folder (:mod:`.output`'s lock).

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
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import DiskFullError, InputError, PathLike
from ..io import fsync_folder, set_write_guard
from . import output
from .output import MARKER, acquire, read_marker, release

set_write_guard(output.GUARD)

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
    data = read_marker(Path(folder))
    if data is None:
        return None
    return str(data.get("program", "?"))


def write_marker(folder: Path, program: str, files: dict | None = None) -> None:
    """Mark ``folder`` as ours (the first file written into it), recording ``files``."""
    output.write_marker_data(Path(folder), output.new_marker(program, files))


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


def claim(out: PathLike, program: str, inputs: Iterable[PathLike | None] = (), shared: bool = False) -> Path:
    """Make ``out`` an output folder of ours and return it resolved (see the
    module docstring): created with the marker when absent or empty, reused
    when ours, refused otherwise. The folder is this process's to write until
    :func:`finish` (or the program's end): another live program writing it
    is refused, and so is this one while another writes it (``shared``: a
    folder several shards write at once, a dataset)."""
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
    acquire(target, program, shared=shared)
    return target


def finish(folder: PathLike) -> None:
    """A program has written all of ``folder`` (claimed): it is complete, and
    free for the next program to write."""
    release(resolve(folder), complete=True)


def remove_ours(path: PathLike, leave_others: bool = False) -> list[Path]:
    """Remove ``path`` (a file or a folder) of an output folder, but only what
    perfception wrote and recorded. Anything else in it is refused in one
    line naming it, before anything is removed, or with ``leave_others``
    left where it is (with the folders that hold it); returns what was left."""
    import stat as st

    from ..io import remove_file

    path = Path(path)
    if not os.path.lexists(path):
        return []
    if not path.is_dir() or path.is_symlink():
        if leave_others:
            try:
                remove_file(path)
            except InputError:
                return [path]
            return []
        remove_file(path)
        return []
    owner = output.owner_of(path)
    nested = is_ours(path)
    left = not_ours(path)
    if left and not leave_others:
        output.refuse(left)
    keep = set(left)
    for sub, dirs, files in os.walk(path, topdown=False):
        for name in sorted(files, key=lambda n: n in output.MACHINERY):  # a folder's record goes last
            p = Path(sub) / name
            if p in keep:
                continue
            if nested or owner is None or owner.fresh:
                p.unlink()
            else:
                remove_file(p)
        for name in dirs:
            d = Path(sub) / name
            if st.S_ISLNK(os.lstat(d).st_mode):
                continue
            try:
                d.rmdir()
            except OSError:
                pass
    try:
        path.rmdir()
    except OSError:
        pass
    return sorted(keep)


def not_ours(path: PathLike) -> list[Path]:
    """What of ``path`` (a file or a folder in an output folder) perfception
    did not write and record, so may not remove: a folder of its own (marked)
    by its own record, else by the output folder's."""
    path = Path(path)
    if not os.path.lexists(path):
        return []
    if path.is_dir() and not path.is_symlink():
        return output.unrecorded(path) if is_ours(path) else unrecorded_in(output.owner_of(path), path)
    owner = output.owner_of(path)
    if owner is None or owner.fresh:
        return []
    return [path] if output.recorded(output.record_folder(owner, path), path) is not None else []


def unrecorded_in(owner, path: Path) -> list[Path]:
    """Files below ``path`` (in an output folder, not marked itself) that the folder's record does not list."""
    if owner is None or owner.fresh:
        return []
    found = []
    for sub, dirs, files in os.walk(path):
        for name in [*files, *(d for d in dirs if os.path.islink(os.path.join(sub, d)))]:
            p = Path(sub) / name
            folder = output.record_folder(owner, p)
            if output.recorded(folder, p) is not None:
                found.append(p)
    return found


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
        raise InputError(
            out, "is a file (or folder) that perfception did not write", _NOT_OURS_FIX.replace("empty it", "delete it")
        )
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except PermissionError as e:
        raise InputError(out, f"cannot be written ({e.strerror})", "choose a folder you may write to") from None
    if is_ours(target.parent):  # a file into one of our folders (an evaluation into its run): recorded, one writer
        acquire(target.parent, marker_program(target.parent) or "perfception")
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
    if existed and is_ours(target):
        output.refuse_unrecorded(out, target)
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
    created = not os.path.lexists(target)
    try:
        target.mkdir(parents=True, exist_ok=True)
        if created:
            write_marker(target, program)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    except PermissionError as e:
        raise InputError(out, f"cannot be written ({e.strerror})", "choose a folder you may write to") from None
    try:
        acquire(target, program)  # the one writer: held until the new folder is in place
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; results should not be
    try:
        write_marker(tmp, program)
        acquire(tmp, program, fresh=True)
        yield tmp
        release(tmp)
        _record_all(tmp, program)
        output.refuse_unrecorded(out, target)  # a file someone added while this ran
        replace_folder(tmp, target)
        release(target, complete=False)
    except DiskFullError as e:
        _abandon(tmp, target, created)
        where = target / e.path.relative_to(tmp) if e.path.is_relative_to(tmp) else e.path
        raise DiskFullError(where, limit=e.limit) from None
    except BaseException:
        _abandon(tmp, target, created)
        raise


def _record_all(tmp: Path, program: str) -> None:
    """Record every file of a finished temporary folder in its marker (sizes)."""
    files = {}
    for sub, _, names in os.walk(tmp):
        for name in names:
            p = Path(sub) / name
            if name in output.MACHINERY or os.path.islink(p):
                continue
            files[p.relative_to(tmp).as_posix()] = os.lstat(p).st_size
    write_marker(tmp, program, files)


def _abandon(tmp: Path, target: Path, created: bool) -> None:
    """Remove a failed run's temporary folder (and the target it created, still empty)."""
    release(tmp)
    shutil.rmtree(tmp, ignore_errors=True)
    if created and {p.name for p in target.iterdir()} <= output.MACHINERY:
        shutil.rmtree(target, ignore_errors=True)
    release(target, complete=False)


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
