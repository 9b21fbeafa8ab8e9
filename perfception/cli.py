"""What every command-line program in ``apps/`` shares: error reporting
and exit codes. Library code raises; only these wrappers print and exit."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from .errors import PerfceptionError


def run_app(main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None) -> None:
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


def parse_size(text: str | None, option: str = "--image-size", allow_native: bool = True):
    """``"320x240"`` -> (320, 240); ``"native"`` -> None (when allowed)."""
    from .errors import InputError

    if text is None or (allow_native and text.lower() == "native"):
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(
            None,
            f"{option} {text!r} is not WIDTHxHEIGHT",
            "write it like 320x240" + (", or 'native'" if allow_native else ""),
        ) from None
    if w <= 0 or h <= 0:
        raise InputError(None, f"{option} {text!r} must be positive", "write it like 320x240")
    return (w, h)


def parse_intrinsics(text: str | None, option: str = "--color-intrinsics"):
    """``"525,525,320,240"`` -> (fx, fy, cx, cy) in pixels, or None."""
    from .errors import InputError

    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4:
        raise InputError(None, f"{option} {text!r} is not fx,fy,cx,cy", "write four numbers, like 525,525,320,240")
    return vals
