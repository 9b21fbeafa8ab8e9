"""Run a program of ``apps/`` inside the test process, as its script would run it.

Each ``apps/NAME.py`` is ``run_app(perfception.apps.NAME.main)``; calling that
here gives the same exit status, stdout and stderr as a fresh interpreter
without paying 2-3 s of imports per run (about 80 runs in the suite). What a
program may change for its process is put back afterwards: the working
directory, the environment, torch's thread count and the signal handlers.
``tests/test_cli.py`` still runs every script in its own interpreter, and the
kill-and-resume tests start real processes to kill.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import signal
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class InProcessRun:
    """A finished run: exit status, what it printed, and whether a traceback escaped."""

    returncode: int
    stdout: str
    stderr: str
    traceback: bool


def run_in_process(program: str, argv: list, cwd: Path, env: dict | None = None) -> InProcessRun:
    """``apps/<program>.py ARGV`` run in ``cwd`` with ``env`` added to the environment."""
    import torch

    from perfception.cli import run_app

    module = importlib.import_module(f"perfception.apps.{program}")
    stdout, stderr = io.StringIO(), io.StringIO()
    old_cwd, old_env, old_threads = os.getcwd(), dict(os.environ), torch.get_num_threads()
    old_handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    os.environ.update(env or {})
    os.chdir(cwd)
    tb = False
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                run_app(module.main, [str(a) for a in argv])
                code = 0
            except SystemExit as e:  # as the interpreter ends: a message is printed, status 1
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                if not isinstance(e.code, (int, type(None))):
                    print(e.code, file=sys.stderr)
            except BaseException:  # what run_app let through is a traceback for a user
                traceback.print_exc()
                tb, code = True, 1
    finally:
        os.chdir(old_cwd)
        os.environ.clear()
        os.environ.update(old_env)
        torch.set_num_threads(old_threads)
        for s, h in old_handlers.items():
            signal.signal(s, h)
    return InProcessRun(code, stdout.getvalue(), stderr.getvalue(), tb)
