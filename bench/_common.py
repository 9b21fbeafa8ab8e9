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
    "verdict",
    "welch",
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


def welch(mean_a: float, std_a: float, mean_b: float, std_b: float, n: int) -> dict:
    """Welch's t-test of ``b`` against ``a`` (each the mean and sample standard
    deviation of ``n`` seeds): the difference, t, the Welch-Satterthwaite
    degrees of freedom and the two-sided p-value."""
    from scipy import stats

    diff = mean_b - mean_a
    va, vb = std_a**2 / n, std_b**2 / n
    if va + vb == 0:  # no spread at all: any difference is certain, none is not one
        return {"diff": diff, "t": float("inf") if diff else 0.0, "dof": float(2 * n - 2), "p": 0.0 if diff else 1.0}
    res = stats.ttest_ind_from_stats(mean_b, std_b, n, mean_a, std_a, n, equal_var=False)
    dof = (va + vb) ** 2 / (va**2 / (n - 1) + vb**2 / (n - 1))
    return {"diff": diff, "t": float(res.statistic), "dof": float(dof), "p": float(res.pvalue)}


def verdict(mean_a: float, std_a: float, mean_b: float, std_b: float, n: int, scale: float = 100.0) -> str:
    """Does ``b`` beat ``a`` over ``n`` seeds: "yes" only when Welch's test
    gives p < 0.05 and ``b`` is higher; "no, it is lower" at p < 0.05 the other
    way; else "not shown". The difference is printed times ``scale`` (points)."""
    if n < 2:
        return "not shown (one seed: no spread to test)"
    w = welch(mean_a, std_a, mean_b, std_b, n)
    word = "yes" if w["p"] < 0.05 and w["diff"] > 0 else "no, it is lower" if w["p"] < 0.05 else "not shown"
    return (
        f"{word} ({scale * w['diff']:+.1f} points; Welch t = {w['t']:.2f}, {w['dof']:.1f} degrees of freedom, "
        f"p = {w['p']:.3f}; {n} seeds)"
    )


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def emit(result: dict, as_json: bool, lines: list[str]) -> None:
    if as_json:
        print(json.dumps(result, indent=1))
    else:
        print("\n".join(lines))
