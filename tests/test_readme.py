"""The README's commands use options the programs have."""

from __future__ import annotations

import contextlib
import importlib
import io
import re
import shlex

import pytest

from tests.conftest import REPO

SUBCOMMANDS = {"segment", "classify", "make_synthetic"}


def _commands() -> dict:
    """(program, subcommand) -> the flags the README gives it."""
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```sh\n(.*?)```", text, flags=re.S)
    out: dict = {}
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            m = re.search(r"\$PY apps/(\w+)\.py(.*)", line)
            if not m:
                continue
            words = shlex.split(m.group(2).split("#")[0])
            sub = words[0] if m.group(1) in SUBCOMMANDS and words else None
            flags = {w.split("=")[0] for w in words if w.startswith("--")}
            out.setdefault((m.group(1), sub), set()).update(flags)
    return out


def _help(program: str, sub: str | None) -> str:
    """``apps/PROGRAM.py [SUB] --help``, in this process (the programs' own parsers)."""
    module = importlib.import_module(f"perfception.apps.{program}")
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        module.main([*([sub] if sub else []), "--help"])
    return out.getvalue()


def test_every_option_the_readme_gives_a_program_is_one_it_has():
    commands = _commands()
    assert ("fit", None) in commands and ("segment", "train") in commands and ("convert", None) in commands
    missing = []
    for (program, sub), flags in sorted(commands.items(), key=str):
        helptext = _help(program, sub)
        have = set(re.findall(r"--[a-z0-9][a-z0-9.-]*", helptext))
        missing += [f"{program} {sub or ''} {f}".replace("  ", " ") for f in sorted(flags - have)]
    assert not missing, f"README options the programs do not have: {missing}"
