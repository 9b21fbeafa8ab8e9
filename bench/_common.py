"""Shared by the benchmarks: where the samples are, and result printing."""

from __future__ import annotations

import json
import resource
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from perfception.shared_data import KITCHEN, LEGO, SHARED_DATA  # noqa: E402  (after the path)

__all__ = ["KITCHEN", "LEGO", "SHARED_DATA", "REPO", "emit", "peak_rss_mb", "require"]


def require(path: Path, what: str) -> Path:
    if not path.exists():
        sys.exit(f"error: {what} is not at {path}; set PERFCEPTION_SHARED_DATA to the folder holding it")
    return path


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def emit(result: dict, as_json: bool, lines: list[str]) -> None:
    if as_json:
        print(json.dumps(result, indent=1))
    else:
        print("\n".join(lines))
