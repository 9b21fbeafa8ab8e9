"""Errors that reach the user.

Every error caused by input (a file, a folder, an option) is an
:class:`InputError` that names the path, says what is wrong with it and how
to fix it. The command-line wrappers (:mod:`perfception.cli`) print the
message and exit with a status that tells the kinds apart, so scripts that
build many scenes can sort failures without parsing text.
"""

from __future__ import annotations

from pathlib import Path

PathLike = str | Path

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
        where = f"{self.path}: " if self.path is not None else ""
        text = f"{where}{problem.rstrip('.')}."
        if fix:
            text += f" Fix: {fix.rstrip('.')}."
        super().__init__(text)


class DefectiveSceneError(PerfceptionError):
    """A scene that was read correctly but cannot be converted (too few sharp
    frames, no valid depth left, ...)."""

    exit_code = EXIT_DEFECTIVE

    def __init__(self, path: PathLike | None, reason: str):
        self.path = Path(path) if path is not None else None
        self.reason = reason
        where = f"{self.path}: " if self.path is not None else ""
        super().__init__(f"{where}defective scene: {reason}")
