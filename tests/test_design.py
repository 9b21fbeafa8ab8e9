"""The package's layering: one strict order of subpackages, each importing
only those before it (and the core), and from outside only what its
DESIGN.md's "May import" line names. No exceptions per package."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "perfception"
#: the stages, in the order data flows; each may import the core and the stages before it
ORDER = ("geometry", "radiance", "dataset", "learn", "export", "apps")
#: the core: modules every stage may use (errors, options, files, the run layer, ...)
CORE = ("errors", "options", "io", "resources", "progress", "shapes", "extension", "exports", "run", "_code_log")


def allowed_third_party(design: Path) -> list:
    """The backticked names of the "May import" paragraph that are not perfception's."""
    text = design.read_text()
    start = text.index("**May import.**")
    end = text.find("\n\n", start)
    para = " ".join(text[start + len("**May import.**") : end if end > 0 else None].split())
    names = re.findall(r"`([A-Za-z_][\w.]*)`", para)
    return [n for n in names if not n.startswith("perfception")]


def imports_of(files) -> dict:
    """Every module the files import (relative imports resolved): name -> first file."""
    found = {}
    for f in files:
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


def core_files():
    return sorted(p for p in PACKAGE.glob("*.py")) + sorted((PACKAGE / "run").rglob("*.py"))


def _first_party_ok(name: str, allowed: tuple) -> bool:
    parts = name.split(".")
    if parts[0] != "perfception":
        return True
    return len(parts) == 1 or parts[1] in allowed


def test_the_may_import_lines_parse():
    assert allowed_third_party(PACKAGE / "geometry" / "DESIGN.md")[:2] == ["numpy", "scipy"]
    assert "torch" not in allowed_third_party(PACKAGE / "geometry" / "DESIGN.md")
    assert "torch" in allowed_third_party(PACKAGE / "learn" / "DESIGN.md")


@pytest.mark.parametrize("sub", ORDER)
def test_a_stage_imports_only_the_stages_before_it(sub):
    own = ORDER.index(sub)
    allowed = (*CORE, *ORDER[: own + 1], "cli" if sub == "apps" else "")
    third = allowed_third_party(PACKAGE / sub / "DESIGN.md")
    bad = []
    for name, where in imports_of(sorted((PACKAGE / sub).rglob("*.py"))).items():
        top = name.split(".")[0]
        if top in sys.stdlib_module_names:
            continue
        if top == "perfception":
            if not _first_party_ok(name, allowed):
                bad.append(f"{name} (in {where}; {sub} comes before it)")
        elif not any(name == a or name.startswith(a + ".") for a in third):
            bad.append(f"{name} (in {where}; not in {sub}/DESIGN.md's May import line)")
    assert not bad, f"perfception/{sub} imports: {', '.join(bad)}"


#: radiance's stages, in the order data flows; each may import the ones before it,
#: its config (which imports no stage) and the presets (which import only the config)
RADIANCE_STAGES = ("grid", "render", "formats", "evaluate", "train")
#: the backend seam: every op twice (the compiled kernel's calls, the PyTorch
#: path's), reached only through render/backend.py's Backend
RADIANCE_SEAM = ("_kernel", "_torch_impl")


@pytest.mark.parametrize("stage", RADIANCE_STAGES)
def test_a_radiance_stage_imports_only_the_stages_before_it_and_exports_its_entry_points(stage):
    import importlib

    own = RADIANCE_STAGES.index(stage)
    allowed = ("config", "presets", *RADIANCE_STAGES[: own + 1])
    bad = []
    for name, where in imports_of(sorted((PACKAGE / "radiance" / stage).rglob("*.py"))).items():
        part = name.split(".")[2] if name.startswith("perfception.radiance.") else None
        if part is None or part in allowed:
            continue
        if part in RADIANCE_SEAM and str(where) == "perfception/radiance/render/backend.py":
            continue  # the one door to the seam
        bad.append(f"{name} (in {where})")
    assert not bad, f"perfception/radiance/{stage} imports later stages or the seam: {', '.join(bad)}"
    module = importlib.import_module(f"perfception.radiance.{stage}")
    assert module.__all__ and all(getattr(module, n) is not None for n in module.__all__)
    flat = sorted(p.name for p in (PACKAGE / "radiance").glob("*.py"))
    shared = ["__init__.py", "_kernel.py", "_torch_impl.py", "config.py", "presets.py"]
    assert flat == shared, f"modules outside a stage: {flat}"
    config = imports_of([PACKAGE / "radiance" / "config.py"])
    assert not [n for n in config if n.startswith("perfception.radiance.")], "the config imports no stage"
    presets = imports_of([PACKAGE / "radiance" / "presets.py"])
    assert [n for n in presets if n.startswith("perfception.radiance.")] == ["perfception.radiance.config"]


def test_every_compiled_call_is_in_a_seam_module():
    """``mod.<op>(...)`` on a compiled kernel happens in _kernel.py only (one
    per package), never in the code that picks a backend."""
    import re

    allowed = {PACKAGE / "radiance" / "_kernel.py", PACKAGE / "learn" / "sparse" / "_kernel.py"}
    calls = re.compile(r"\bmod\.[a-z_]+\(")
    bad = [
        f"{p.relative_to(PACKAGE.parent)}:{i}"
        for p in sorted(PACKAGE.rglob("*.py"))
        if p not in allowed
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if calls.search(line)
    ]
    assert not bad, f"compiled calls outside the seam: {bad}"


def test_the_sparse_functions_hold_no_module_and_the_modules_hold_no_op():
    """torchsparse's split: ``learn/sparse/functional`` imports no ``nn.Module``
    layer and defines none; ``modules.py`` reaches the ops only through it
    (never the seam), so a layer is a wrapper and an op has one home."""
    sparse = PACKAGE / "learn" / "sparse"
    for p in sorted((sparse / "functional").glob("*.py")):
        tree = ast.parse(p.read_text())
        classes = [n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)]
        modules = [c.name for c in classes if any(ast.unparse(b).endswith(("Module", "BatchNorm1d")) for b in c.bases)]
        assert not modules, f"{p.name} defines layers: {modules}"
        assert not any(n.endswith("sparse.modules") for n in imports_of([p])), f"{p.name} imports the layers"
    layers = imports_of([sparse / "modules.py"])
    assert not [n for n in layers if n.endswith(("_kernel", "_torch_impl", "backend"))], "modules.py calls the seam"
    assert any(n.endswith("sparse.functional") for n in layers)


def test_the_core_imports_no_stage():
    bad = [
        f"{n} (in {w})"
        for n, w in imports_of(core_files()).items()
        if n.startswith("perfception.") and n.split(".")[1] not in (*CORE, "cli", "apps", "__init__")
    ]
    # perfception/cli.py is the apps' helper; perfception/__main__.py runs the apps
    assert not bad, f"core modules import stages: {', '.join(bad)}"


def test_no_private_name_is_imported_across_modules():
    bad = []
    for f in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("perfception")):
                bad += [
                    f"{a.name} (in {f.relative_to(PACKAGE.parent)})"
                    for a in node.names
                    if a.name.startswith("_") and not a.name.endswith("__")
                ]
    assert not bad, f"private names imported from other modules: {', '.join(bad)}"


def test_importing_the_dataset_package_is_cheap():
    heavy = ("torch", "open3d", "ray", "cv2")
    code = f"import sys, perfception.dataset; print(sorted(m for m in {heavy!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_library_code_never_reads_sys_argv():
    bad = [
        str(f.relative_to(PACKAGE.parent))
        for f in sorted(PACKAGE.rglob("*.py"))
        if "sys.argv" in f.read_text() and f.parent.name != "apps" and f.name not in ("cli.py", "__main__.py")
    ]
    assert not bad, bad


#: the longest a C++ source may be: past it a file holds two concerns, to be split
MAX_CPP_LINES = 400


def test_every_cpp_source_fits_the_page():
    sources = sorted(PACKAGE.rglob("*.cpp")) + sorted(PACKAGE.rglob("*.h"))
    assert sources, "no C++ sources found"
    long = {str(p.relative_to(PACKAGE)): n for p in sources if (n := len(p.read_text().splitlines())) > MAX_CPP_LINES}
    assert not long, f"C++ files over {MAX_CPP_LINES} lines (split them by concern): {long}"


def test_no_line_of_the_package_is_pinned_against_the_formatter():
    """Lines are fitted to 120 columns (E501 is on), never pinned: no
    ``# fmt: skip`` / ``# fmt: off`` / ``# noqa: E501`` in perfception/."""
    pins = [
        f"{p.relative_to(PACKAGE.parent)}:{i}"
        for p in sorted(PACKAGE.rglob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if re.search(r"#\s*(fmt:\s*(skip|off)|noqa:\s*E501)", line)
    ]
    assert not pins, f"pinned lines (wrap them instead): {pins[:10]}"
    config = (PACKAGE.parent / "pyproject.toml").read_text()
    ignored = re.search(r"^ignore\s*=\s*\[(.*?)\]", config, re.M | re.S)
    assert ignored and "E501" not in ignored.group(1), "E501 (lines over 120 columns) must not be ignored"


def test_benchmarks_never_import_the_tests():
    """What a bench shares with the tests lives in testkit/ (oracles, the
    bad-input catalogue, data paths), never in a test module."""
    bench = PACKAGE.parent / "bench"
    bad = [
        f"{name} (in {where})"
        for name, where in imports_of_anywhere(sorted(bench.glob("*.py"))).items()
        if name == "tests" or name.startswith("tests.")
    ]
    assert not bad, f"benchmarks import test modules: {', '.join(bad)}"


def imports_of_anywhere(files) -> dict:
    """Every absolute module name the files import: name -> first file."""
    found = {}
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            for n in names:
                found.setdefault(n, f.name)
    return found
