"""Errors that reach the user.

Every error caused by input (a file, a folder, an option) is an
:class:`InputError` that names the path, says what is wrong with it and how
to fix it. The command-line wrappers (:mod:`perfception.cli`) print the
message and exit with a status that tells the kinds apart, so scripts that
build many scenes can sort failures without parsing text.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

PathLike = str | Path

#: an option named in a message: ``${resume}``, ``${align.steps}`` (a field of a
#: config or a keyword of a library function)
_OPTION = re.compile(r"\$\{([A-Za-z_][\w.]*)\}")


def name_options(text: str, namer: Callable[[str], str] | None = None) -> str:
    """``text`` with each ``${field}`` written as ``namer(field)`` (the field
    itself by default). Library messages name fields, not flags; the
    command-line wrappers pass a namer that gives each field's flag."""
    return _OPTION.sub(lambda m: (namer or str)(m.group(1)), text)


#: Exit status for bad input (unreadable, inconsistent or wrongly scaled data).
EXIT_INPUT = 2
#: Exit status for a scene that was read fine but is unusable (for example,
#: too few sharp frames). ``summary.json`` says why.
EXIT_DEFECTIVE = 3


class PerfceptionError(Exception):
    """Base class of the errors this package raises on purpose."""

    exit_code = 1


class InputError(PerfceptionError, ValueError):
    """Input that cannot be used as it is.

    The message reads ``<path>: <problem>. Fix: <fix>`` so that the first thing
    a user sees is which file to look at.
    """

    exit_code = EXIT_INPUT

    def __init__(self, path: PathLike | None, problem: str, fix: str = ""):
        self.path = Path(path) if path is not None else None
        self.problem = problem
        self.fix = fix
        super().__init__(self.message())

    def message(self, namer: Callable[[str], str] | None = None) -> str:
        """The one-line message, options named by ``namer`` (see :func:`name_options`)."""
        where = f"{self.path}: " if self.path is not None else ""
        text = f"{where}{self.problem.rstrip('.')}."
        if self.fix:
            text += f" Fix: {self.fix.rstrip('.')}."
        return name_options(" ".join(text.split()), namer)


class DefectiveSceneError(PerfceptionError):
    """A scene that was read correctly but cannot be converted (too few sharp
    frames, no valid depth left, ...)."""

    exit_code = EXIT_DEFECTIVE

    def __init__(self, path: PathLike | None, reason: str):
        self.path = Path(path) if path is not None else None
        self.reason = reason
        where = f"{self.path}: " if self.path is not None else ""
        super().__init__(f"{where}defective scene: {reason}")


class DiskFullError(PerfceptionError):
    """A write that ran out of space (or quota), or past the process's
    file-size limit (``ulimit -f``, a scheduler's ``EFBIG``: ``limit`` in
    bytes). The file it was to replace is left as it was: every write goes to
    a temporary file first."""

    def __init__(self, path: PathLike, limit: int | None = None):
        self.path = Path(path)
        self.limit = limit
        if limit is not None:
            text = (
                f"{self.path}: the file is larger than this process may write (a file-size limit of {limit:,} bytes, "
                "ulimit -f); nothing was replaced. Fix: raise the limit (ulimit -f, or the scheduler's file-size "
                "option), or write a smaller output"
            )
        else:
            text = f"no space left on {file_system_of(self.path)} writing {self.path}; nothing was replaced"
        super().__init__(text)


def file_system_of(path: PathLike) -> str:
    """The device a path is stored on and where it is mounted
    (``/dev/vda (mounted at /)``), from ``/proc/self/mounts``; the mount point
    alone where that file is missing."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    p = p.resolve()
    best, device = Path("/"), ""
    try:
        for line in Path("/proc/self/mounts").read_text().splitlines():
            fields = line.split()
            if len(fields) < 2:
                continue
            mount = Path(fields[1].replace("\\040", " "))
            if (p == mount or mount in p.parents) and len(mount.parts) >= len(best.parts):
                best, device = mount, fields[0]
    except OSError:
        pass
    return f"{device} (mounted at {best})" if device else str(best)
