"""Each subpackage imports only what its DESIGN.md's "May import" line allows."""

import ast
import re
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "perfception"
SUBPACKAGES = ("geometry", "radiance", "learn", "dataset", "export", "apps")


def allowed_imports(design: Path) -> list:
    """The backticked module names of the "May import" paragraph's sentences,
    leaving out those that start with Never, Not or No (the forbidden ones)."""
    text = design.read_text()
    start = text.index("**May import.**")
    end = text.find("\n\n", start)
    para = " ".join(text[start + len("**May import.**") : end if end > 0 else None].split())
    names = []
    for sentence in re.split(r"(?<=[.)])\s+(?=[A-Z(])", para):
        if not re.match(r"(Never|Not|No)\b|\(`tests/", sentence):
            names += [n for n in re.findall(r"`([A-Za-z_][\w.]*)`", sentence)]
    return names


def imports_of(sub: str) -> dict:
    """Every module a subpackage's files import (relative imports resolved): name -> first file."""
    found = {}
    for f in sorted((PACKAGE / sub).rglob("*.py")):
        pkg = ["perfception", *f.relative_to(PACKAGE).with_suffix("").parts[:-1]]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    names = [".".join(pkg[: len(pkg) - node.level + 1] + ([node.module] if node.module else []))]
                else:
                    names = [node.module]
            else:
                continue
            for n in names:
                found.setdefault(n, f.relative_to(PACKAGE.parent))
    return found


def test_the_may_import_lines_parse():
    assert allowed_imports(PACKAGE / "geometry" / "DESIGN.md")[:2] == ["numpy", "scipy"]
    assert "torch" not in allowed_imports(PACKAGE / "geometry" / "DESIGN.md")
    assert "perfception.radiance.scene_file" in allowed_imports(PACKAGE / "learn" / "DESIGN.md")


@pytest.mark.parametrize("sub", SUBPACKAGES)
def test_imports_follow_the_design_note(sub):
    allowed = allowed_imports(PACKAGE / sub / "DESIGN.md")
    own = f"perfception.{sub}"
    bad = []
    for name, where in imports_of(sub).items():
        top = name.split(".")[0]
        # the package root holds only its version
        if top in sys.stdlib_module_names or name in (own, "perfception") or name.startswith(own + "."):
            continue
        if not any(name == a or name.startswith(a + ".") for a in allowed):
            bad.append(f"{name} (in {where})")
    assert not bad, f"perfception/{sub}/DESIGN.md does not allow: {', '.join(bad)}"
