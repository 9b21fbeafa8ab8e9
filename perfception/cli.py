"""What every command-line program in ``apps/`` shares: error reporting
and exit codes. Library code raises; only these wrappers print and exit."""

from __future__ import annotations

import sys
from typing import Callable, Optional, Sequence

from .errors import PerfceptionError


def run_app(main: Callable[[Optional[Sequence[str]]], Optional[int]], argv: Optional[Sequence[str]] = None) -> None:
    """Run ``main(argv)`` and exit with its status; a :class:`PerfceptionError`
    becomes a one-line ``error: ...`` on stderr and its own exit code."""
    try:
        rc = main(argv)
    except PerfceptionError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(int(rc or 0))
