"""Which of the repository's files a process ran: what a benchmark's
record depends on (``bench/report.py`` sets ``PERFCEPTION_CODE_LOG`` and
hashes the files named, so a record knows when the code it measured has
changed since).

At exit, every loaded module whose file lies in the repository, the
``__main__`` script, and the C++ sources of every kernel that was built
(:data:`perfception.extension.LOADED_SOURCES`) are appended to the log, one
path a line (``O_APPEND``: the bench's child processes append beside it).
"""

from __future__ import annotations

import atexit
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def files_used() -> set[str]:
    """The repository's files this process has run so far (paths relative to the repository)."""
    paths = set()
    for module in list(sys.modules.values()):
        f = getattr(module, "__file__", None)
        if f:
            paths.add(Path(f))
    main = sys.modules.get("__main__")
    if main is not None and getattr(main, "__file__", None):
        paths.add(Path(main.__file__))
    ext = sys.modules.get("perfception.extension")
    if ext is not None:
        paths |= {Path(p) for p in getattr(ext, "LOADED_SOURCES", ())}
    out = set()
    for p in paths:
        if not p.is_absolute():  # some extension modules name a bare file; it is not the repository's
            continue
        try:
            rel = p.resolve().relative_to(REPO)
        except (ValueError, OSError):
            continue
        if rel.parts and rel.parts[0] not in (".venv", "build"):
            out.add(str(rel))
    return out


def _write(log: str) -> None:
    text = "".join(f"{p}\n" for p in sorted(files_used()))
    try:
        fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, text.encode())
        finally:
            os.close(fd)
    except OSError:
        # A process under a file-size limit (ulimit -f: a bad-input case), on a
        # full disk or a read-only log must end as it would without the log:
        # an error here printed a traceback at exit. The other processes of
        # the bench log the same files.
        pass


def start(log: str) -> None:
    """Append this process's files to ``log`` when it exits."""
    atexit.register(_write, log)
