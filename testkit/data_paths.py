"""Where the real data samples live, for the tests and the benchmarks.

``../shared/data`` beside the repository (set ``PERFCEPTION_SHARED_DATA``
to point elsewhere): research-only samples that are not redistributed with
the project (each folder has a ``SOURCE.md``). The MIT-licensed label-fusion
frames are also bundled in ``samples/``.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # this file is testkit/data_paths.py
SHARED_DATA = Path(os.environ.get("PERFCEPTION_SHARED_DATA", REPO.parent / "shared" / "data"))
KITCHEN = SHARED_DATA / "7scenes-kitchen-tsdfpy" / "data"
LEGO = SHARED_DATA / "nerf-synthetic-lego" / "lego"
FOX = SHARED_DATA / "ingp-fox-50"
LABELFUSION = REPO / "samples" / "labelfusion"
#: svox2's Python package (BSD-2), the oracle of the svox2 conversion tests: never copied, only imported
SVOX2_REFERENCE = Path(os.environ.get("PERFCEPTION_SVOX2", SHARED_DATA.parent / "reference" / "svox2-ee80e2c"))
#: PeRFception's own code at the commit that wrote the releases (Apache-2.0): its hooks are read and run, never copied
PERFCEPTION_REFERENCE = Path(
    os.environ.get("PERFCEPTION_REFERENCE", SHARED_DATA.parent / "reference" / "perfception-a3c34d4")
)


def app_command(program: str, *args) -> list[str]:
    """``apps/<program>.py`` with ``args`` as a fresh interpreter runs it (a user's command line)."""
    import sys

    return [sys.executable, str(REPO / "apps" / f"{program.removesuffix('.py')}.py"), *map(str, args)]
