"""The command-line programs: one module per program, each with a
``main(argv)`` that parses options (generated from the configs, see
:mod:`perfception.cli`) and calls the library.

They run as ``python apps/NAME.py`` (the documented interface: thin
launchers beside the package), as ``perfception NAME`` (one command with
subcommands) or as ``perfception-NAME`` (console entry points in
``setup.cfg``).
"""

from __future__ import annotations

import importlib
import sys

#: subcommand -> module of this package
PROGRAMS = {
    "build-dataset": "build_dataset",
    "classify": "classify",
    "convert": "convert",
    "demo": "demo",
    "export": "export",
    "fit": "fit",
    "init-from-depth": "init_from_depth",
    "make-synthetic": "make_synthetic",
    "render": "render",
    "scene-info": "scene_info",
    "segment": "segment",
}


def run_program(name: str, argv: list[str] | None = None) -> None:
    """Run one program with ``argv`` (the process's arguments when None) and exit."""
    from ..cli import run_app

    module = importlib.import_module(f"{__name__}.{PROGRAMS[name]}")
    run_app(module.main, argv)


def main() -> None:
    """``perfception PROGRAM [options]``."""
    args = sys.argv[1:]
    if not args or args[0] in ("-h", "--help") or args[0] not in PROGRAMS:
        first = {
            n: (importlib.import_module(f"{__name__}.{m}").__doc__ or "").splitlines()[0] for n, m in PROGRAMS.items()
        }
        text = "usage: perfception PROGRAM [options]   (perfception PROGRAM --help for its options)\n\n"
        text += "\n".join(f"  {n:<16} {d}" for n, d in first.items())
        if args and args[0] not in ("-h", "--help"):
            print(f"perfception: unknown program {args[0]!r}\n\n{text}", file=sys.stderr)
            sys.exit(2)
        print(text)
        sys.exit(0)
    sys.argv[0] = f"perfception {args[0]}"
    run_program(args[0], args[1:])


def _entry(name: str):
    def run() -> None:
        sys.argv[0] = f"perfception-{name}"
        run_program(name)

    run.__name__ = name.replace("-", "_") + "_main"
    run.__doc__ = f"The ``perfception-{name}`` console script."
    return run


# Named *_main so they never shadow the program modules of the same name.
build_dataset_main = _entry("build-dataset")
classify_main = _entry("classify")
convert_main = _entry("convert")
demo_main = _entry("demo")
export_main = _entry("export")
fit_main = _entry("fit")
init_from_depth_main = _entry("init-from-depth")
make_synthetic_main = _entry("make-synthetic")
render_main = _entry("render")
scene_info_main = _entry("scene-info")
segment_main = _entry("segment")
