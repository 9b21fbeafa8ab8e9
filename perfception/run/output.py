"""An output folder while a program writes it: its one writer, the record of
the files perfception wrote there, and whether the folder is complete.

Every output folder holds the marker :data:`MARKER` (see :mod:`.folder`).
Besides the program that made it, the marker records

* ``files``: each file perfception wrote in the folder (its path relative to
  the folder, ``/``-separated) with its size in bytes at the write, or
  ``"append"`` for a log that grows line by line. A program replaces or
  removes only a file the record lists, at the recorded size; any other file
  (one a user added, or changed, or a link) is left alone, and a write that
  would replace it is refused in one line naming it.
* ``state``: ``"complete"``, or ``"writing"`` from the first file a run
  changes until the run ends. Readers of our outputs call
  :func:`require_complete` and refuse a folder a killed run left half-written.

A program that writes a folder holds an exclusive ``flock`` on its
:data:`LOCK` file for its whole life (:func:`acquire`), so a second program
with the same output refuses in one line naming the first one's process id;
the kernel drops the lock when the holder dies, so a killed run never leaves
a folder locked. A dataset is written by several shards at once: it takes a
shared lock instead, its record is merged under a short lock of its own, and
it is never marked ``writing`` (each scene is swapped in whole, the index
replaced: a killed build leaves a consistent dataset, continued by the same
command). Its scenes' folders are checked one by one.

:mod:`perfception.io` calls the :class:`Guard` before and after every file
it writes, so the record and the refusals hold for every writer that uses it:
a write inside a claimed folder whose real path leaves the folder (a linked
``strips/``) is refused, and so is replacing a file the record does not list.
Paths here are absolute and taken lexically below the folder (its own path
resolved once, when claimed): a link inside the folder is never followed.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import stat
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

#: the file that makes a folder ours (its record, see the module docstring)
MARKER = ".perfception.json"
#: the file whose ``flock`` a writer holds
LOCK = ".perfception.lock"
#: the file a shared folder's record is merged under
RECORD_LOCK = ".perfception.record.lock"
#: names that are the folder's machinery, never a result or a user's file
MACHINERY = frozenset({MARKER, LOCK, RECORD_LOCK})

#: programs whose output folders several processes write at once (a dataset's shards)
SHARED_PROGRAMS = frozenset({"build-dataset"})

APPEND = "append"

#: a temporary file :mod:`perfception.io` makes beside its target (mkstemp's
#: eight random characters): ours, whether or not a killed write left it
_TEMPORARY = re.compile(r"\..+\.[A-Za-z0-9_]{8}\.tmp")

_MOVE_OUT = (
    "move it out of the folder (perfception never replaces or deletes a file it did not write), "
    "or choose another output folder"
)


@dataclass
class Output:
    """One output folder this process writes.

    Attributes:
        root: the folder (resolved).
        program: the program writing it (``"fit"``).
        fresh: a temporary folder that :func:`.folder.atomic_folder` fills:
            every file in it is new and ours, recorded when it is complete.
        shared: several processes may write it (a dataset's shards).
        lock_fd: the open lock file (None for a fresh folder).
        pid: the process that claimed it.
    """

    root: Path
    program: str
    fresh: bool = False
    shared: bool = False
    lock_fd: int | None = None
    pid: int = 0


_OUTPUTS: dict[Path, Output] = {}


# --- the marker ---------------------------------------------------------------------


def read_marker(folder: Path) -> dict | None:
    """The marker of ``folder`` as a dict (``{"program": "?"}`` when unreadable), None without one."""
    path = Path(folder) / MARKER
    try:
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode):
        return {"program": "?", "files": {}}
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError):
        return {"program": "?", "files": {}}
    if not isinstance(data, dict):
        return {"program": "?", "files": {}}
    if not isinstance(data.get("files"), dict):
        data["files"] = {}
    return data


def new_marker(program: str, files: dict | None = None) -> dict:
    from .. import __version__

    return {
        "perfception": __version__,
        "program": program,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "state": "complete",
        "files": dict(files or {}),
    }


def write_marker_data(folder: Path, data: dict, durable: bool = True) -> None:
    from ..io import write_json_atomic

    write_json_atomic(Path(folder) / MARKER, data, durable)


@contextmanager
def _record_mutex(output: Output | None, folder: Path) -> Iterator[None]:
    """A short exclusive lock for merging a shared folder's record (a no-op otherwise)."""
    if output is None or not output.shared or output.root != folder:
        yield
        return
    fd = os.open(folder / RECORD_LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _update(folder: Path, output: Output | None, change, durable: bool = False) -> None:
    with _record_mutex(output, folder):
        data = read_marker(folder)
        if data is None:
            return
        if change(data) is not False:
            write_marker_data(folder, data, durable)


# --- the writer's lock -------------------------------------------------------------


def _holder(root: Path) -> str:
    try:
        info = json.loads((root / LOCK).read_text())
        return f"perfception {info['program']} (process {int(info['pid'])})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another perfception program"


def acquire(root: Path, program: str, shared: bool = False, fresh: bool = False) -> Output:
    """Register ``root`` (resolved, marked) as an output of this process and
    take its lock (none for a fresh folder). A folder another live process
    writes is refused, naming its process id."""
    root = Path(root)
    shared = shared or program in SHARED_PROGRAMS
    known = _OUTPUTS.get(root)
    if known is not None and known.pid == os.getpid():
        return known
    if fresh:
        out = Output(root, program, fresh=True, pid=os.getpid())
        _OUTPUTS[root] = out
        return out
    try:
        fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(
                root / LOCK, "is a symbolic link", "remove it; perfception never writes through a link"
            ) from None
        raise InputError(root, f"cannot be written ({e.strerror})", "choose a folder you may write to") from None
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise InputError(
            root,
            f"is being written by {_holder(root)} right now; two programs writing one folder would replace each "
            "other's files",
            "wait for it to finish (or stop it), or choose another output folder",
        ) from None
    if not shared:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"program": program, "pid": os.getpid()}).encode())
    out = Output(root, program, shared=shared, lock_fd=fd, pid=os.getpid())
    _OUTPUTS[root] = out
    return out


def release(root: Path, complete: bool = True) -> None:
    """The run of ``root`` is over: mark it complete (when ``complete`` and it
    was being written) and drop its lock."""
    out = _OUTPUTS.pop(Path(root), None)
    if out is None:
        return
    try:
        if complete and not out.fresh and os.path.isdir(out.root):
            _update(
                out.root,
                out,
                lambda d: d.__setitem__("state", "complete") if d.get("state") == "writing" else False,
                True,
            )
    finally:
        if out.lock_fd is not None and out.pid == os.getpid():
            os.close(out.lock_fd)


def release_all(complete: bool) -> None:
    """Release every output this process claimed (a program's end)."""
    for root in [r for r, o in _OUTPUTS.items() if o.pid == os.getpid()]:
        release(root, complete)


def forget_inherited() -> None:
    """In a forked child: the parent's outputs are the parent's (their locks
    and records), so a child drops them from its registry."""
    for root in [r for r, o in _OUTPUTS.items() if o.pid != os.getpid()]:
        del _OUTPUTS[root]


os.register_at_fork(after_in_child=forget_inherited)


# --- ownership of one path ---------------------------------------------------------


def _lexical(path) -> Path:
    return Path(os.path.abspath(os.fspath(path)))


def owner_of(path) -> Output | None:
    """The innermost output this process writes that holds ``path`` (lexically)."""
    if not _OUTPUTS:
        return None
    p = _lexical(path)
    for folder in (p, *p.parents):  # innermost first: one look-up per level, not one per output
        out = _OUTPUTS.get(folder)
        if out is not None:
            return out
    return None


def record_folder(out: Output, path: Path) -> Path:
    """The marked folder whose record holds ``path``: the nearest one between it and ``out.root``."""
    for folder in path.parents:
        if folder == out.root or out.root not in folder.parents:
            return out.root
        if os.path.isfile(folder / MARKER) and not os.path.islink(folder / MARKER):
            return folder
    return out.root


def _rel(folder: Path, path: Path) -> str:
    return path.relative_to(folder).as_posix()


def _check_real(out: Output, path: Path) -> None:
    """Refuse ``path`` when a link on its way below the folder leads out of it."""
    parent = path.parent
    real = Path(os.path.realpath(parent))
    if real != out.root and out.root not in real.parents:
        link = next((q for q in [parent, *parent.parents] if q == out.root or os.path.islink(q)), parent)
        raise InputError(
            link,
            f"is a symbolic link to {os.path.realpath(link)}, outside the output folder {out.root}",
            "remove the link (perfception never writes through a link), or choose another output folder",
        )


def recorded(folder: Path, path: Path, data: dict | None = None) -> str | None:
    """Why ``path`` (which exists) may not be replaced or removed as ours, or
    None when ``folder``'s record lists it at its size."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    if path.name in MACHINERY or _TEMPORARY.fullmatch(path.name) and stat.S_ISREG(st.st_mode):
        return None
    if stat.S_ISLNK(st.st_mode):
        return f"is a symbolic link (to {os.readlink(path)}) that perfception did not make"
    data = read_marker(folder) if data is None else data
    files = (data or {}).get("files", {})
    rel = _rel(folder, path)
    if stat.S_ISDIR(st.st_mode):
        return None
    if rel not in files:
        return f"was not written by perfception (the record {folder / MARKER} does not list it)"
    size = files[rel]
    # a list: the sizes before and after a replacement that a kill may have cut between its record and its rename
    sizes = size if isinstance(size, list) else [size]
    if APPEND not in sizes and st.st_size not in sizes:
        return f"has changed since perfception wrote it ({sizes[-1]} bytes then, {st.st_size} now)"
    return None


def unrecorded(folder: Path) -> list[Path]:
    """Every file or link under ``folder`` (links not followed) that its
    record (or a nested marked folder's) does not list at its size."""
    found = []
    folder = Path(folder)

    def walk(d: Path, marked: Path, data: dict) -> None:
        try:
            entries = sorted(os.scandir(d), key=lambda e: e.name)
        except OSError:
            return
        for e in entries:
            p = Path(e.path)
            if e.is_symlink():
                found.append(p)
            elif e.is_dir(follow_symlinks=False):
                inner = read_marker(p)
                walk(p, p, inner) if inner is not None else walk(p, marked, data)
            elif recorded(marked, p, data) is not None:
                found.append(p)

    walk(folder, folder, read_marker(folder) or {"files": {}})
    return found


def refuse_unrecorded(out_arg, folder: Path) -> None:
    """Refuse to replace ``folder`` whole while it holds a file that is not ours."""
    left = unrecorded(folder)
    if left:
        refuse(left, f"; replacing the output folder {out_arg} would delete it", root=folder)


def refuse(left: list[Path], suffix: str = "", root: Path | None = None) -> None:
    """Refuse in one line, naming the first of ``left`` (files perfception did
    not write, or that changed) and why, and how many more there are; the
    record consulted is the nearest marked folder above it (up to ``root``)."""
    first = left[0]
    folder = next((f for f in first.parents if f == root or os.path.isfile(f / MARKER)), first.parent)
    why = recorded(folder, first) or "is not a file perfception wrote"
    more = f" (and {len(left) - 1} more)" if len(left) > 1 else ""
    raise InputError(first, f"{why}{more}{suffix}", _MOVE_OUT)


# --- the guard perfception.io calls -------------------------------------------------


class Guard:
    """What :mod:`perfception.io` calls around each write (see the module docstring)."""

    def before_write(self, path, append: bool = False) -> None:
        found = _checked(path, append)
        if found is not None:
            _mark_writing(*found)

    def replacing(self, path, new_size: int) -> None:
        """Just before a temporary file of ``new_size`` bytes is renamed onto
        ``path``: the record takes both sizes, so a kill between the rename
        and :meth:`written` leaves a file the record still lists."""
        path = _lexical(path)
        out = owner_of(path)
        if out is None or out.fresh or path.name in MACHINERY:
            return
        folder = record_folder(out, path)
        rel = _rel(folder, path)
        try:
            old = os.lstat(path).st_size
        except FileNotFoundError:
            old = new_size
        _update(folder, out, lambda d: d["files"].__setitem__(rel, [old, new_size]))

    def preflight(self, paths) -> None:
        """Refuse now, before anything is written, what :meth:`before_write`
        would refuse for any of ``paths`` (a run's whole list of outputs)."""
        for path in paths:
            _checked(path)

    def written(self, path, append: bool = False) -> None:
        path = _lexical(path)
        out = owner_of(path)
        if out is None or out.fresh or path.name in MACHINERY:
            return
        folder = record_folder(out, path)
        size = APPEND if append else os.lstat(path).st_size
        rel = _rel(folder, path)
        _update(folder, out, lambda d: d["files"].__setitem__(rel, size))

    def before_folder(self, path) -> None:
        path = _lexical(path)
        out = owner_of(path)
        if out is None:
            return
        _check_real(out, path / "x")
        if os.path.islink(path):
            raise InputError(
                path,
                f"is a symbolic link (to {os.readlink(path)})",
                "remove the link (perfception never writes through a link), or choose another output folder",
            )

    def before_remove(self, path) -> None:
        found = _checked(path)
        if found is not None:
            _mark_writing(*found)

    def removed(self, path) -> None:
        path = _lexical(path)
        out = owner_of(path)
        if out is None or out.fresh:
            return
        folder = record_folder(out, path)
        rel = _rel(folder, path)
        _update(folder, out, lambda d: d["files"].pop(rel, None) is not None or False)


def _checked(path, append: bool = False) -> tuple[Output, Path] | None:
    """Refuse a write to (or the removal of) ``path`` that leaves its output
    folder through a link, or replaces a file the record does not list (a
    log opened to append may have grown); returns the output and the folder
    whose record holds ``path``, or None when no record of ours is involved."""
    path = _lexical(path)
    out = owner_of(path)
    if out is None:
        return None
    _check_real(out, path)
    if out.fresh or path.name in MACHINERY:
        return None
    folder = record_folder(out, path)
    why = recorded(folder, path)
    if why is not None and not (append and why.startswith("has changed")):
        raise InputError(path, why, _MOVE_OUT)
    return out, folder


def _mark_writing(out: Output, folder: Path) -> None:
    if out.shared and folder == out.root:
        return  # a dataset is never half-written: its scenes are swapped in whole, its index replaced

    def change(d):
        if d.get("state") == "writing":
            return False
        d["state"] = "writing"

    _update(folder, out, change, durable=True)


# --- readers ---------------------------------------------------------------------------


def require_complete(path, what: str = "output") -> None:
    """Refuse to read ``path`` (a file, or a folder) when its folder is one a
    perfception run is writing, or a killed run left half-written."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    data = read_marker(folder)
    if data is None or data.get("state", "complete") != "writing":
        return
    root = Path(os.path.realpath(folder))
    mine = _OUTPUTS.get(root)
    if mine is not None and mine.pid == os.getpid():
        return
    program = data.get("program", "?")
    busy = False
    try:
        fd = os.open(folder / LOCK, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held by any writer, shared or not
        except BlockingIOError:
            busy = True
        finally:
            os.close(fd)
    except OSError:
        pass
    if busy:
        raise InputError(
            path,
            f"is in a folder that {_holder(folder)} is writing right now",
            f"wait for it to finish, then read the {what}",
        )
    raise InputError(
        path,
        f"is in a folder that perfception {program} left half-written (it stopped before finishing)",
        f"run {program} again to finish it (with --resume where it has one), or delete the folder",
    )


GUARD = Guard()
