"""Shared by the benchmarks: where the samples are, and result printing."""

from __future__ import annotations

import json
import resource
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from testkit.data_paths import FOX, KITCHEN, LEGO, SHARED_DATA  # noqa: E402  (after the path)

#: The 7-Scenes Kinect colour camera (fx, fy, cx, cy): the sample ships only
#: the depth camera's 585 px; colour is resampled onto it (--color-intrinsics).
KITCHEN_COLOR_K = (525.0, 525.0, 320.0, 240.0)

__all__ = [
    "FOX",
    "KITCHEN",
    "KITCHEN_COLOR_K",
    "LEGO",
    "REPO",
    "SHARED_DATA",
    "emit",
    "median_time",
    "peak_rss_mb",
    "require",
]


def require(path: Path, what: str) -> Path:
    if not path.exists():
        sys.exit(f"error: {what} is not at {path}; set PERFCEPTION_SHARED_DATA to the folder holding it")
    return path


def median_time(fn, repeats: int, warmup: int = 3) -> float:
    """Median seconds of ``repeats`` calls after ``warmup`` uncounted ones
    (they fault in buffers' pages and fill caches: steady state is what a
    long fit or training run sees)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def emit(result: dict, as_json: bool, lines: list[str]) -> None:
    if as_json:
        print(json.dumps(result, indent=1))
    else:
        print("\n".join(lines))
