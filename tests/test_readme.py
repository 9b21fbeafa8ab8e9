"""The README's commands use options the programs have."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import re
import shlex
import sys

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


def test_the_results_table_is_the_one_bench_report_writes():
    """No figure in the README's table is typed or edited by hand: it is what
    ``bench/report.py`` writes from ``docs/results/*.json`` (rerun
    ``python bench/report.py`` after changing either)."""
    spec = importlib.util.spec_from_file_location("bench_report", REPO / "bench" / "report.py")
    report = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = report  # its dataclasses look their module up there
    spec.loader.exec_module(report)
    block = report.readme_block((REPO / "README.md").read_text())
    assert block is not None, "the README has lost its results markers"
    assert block == report.readme_table(report.load_records())
