"""Repeated timings for the benchmarks: each side of a ratio timed in turn,
in one process, and every repeated figure reported as its median and range.

One run is not a measurement on a shared VM (its speed drifts by tens of
per cent over minutes), so a ratio is taken round by round between sides
that alternate, and the median of those ratios is printed with their range.
"""

from __future__ import annotations

import statistics
import time

__all__ = ["interleaved", "ratio_spread", "spread"]


def spread(values) -> dict:
    """The median of ``values`` and their range ``[min, max]``."""
    values = [float(v) for v in values]
    return {"median": statistics.median(values), "range": [min(values), max(values)]}


def interleaved(sides: dict, rounds: int, warmup: int = 1, calls: dict | None = None) -> dict:
    """Seconds of each side per round, the sides taking turns: ``{name: [s, ...]}``.

    ``sides`` maps a name to a callable doing one unit of work. Each round
    calls every side in turn (``calls[name]`` times, default 1, keeping the
    median), so a drift of the machine's speed lands on both sides of a
    ratio alike; the first ``warmup`` rounds are not counted."""
    calls = calls or {}
    out: dict = {name: [] for name in sides}
    for r in range(warmup + rounds):
        for name, fn in sides.items():
            times = []
            for _ in range(calls.get(name, 1)):
                t = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t)
            if r >= warmup:
                out[name].append(statistics.median(times))
    return out


def ratio_spread(times: dict, num: str, den: str) -> dict:
    """The round-by-round ratio ``times[num] / times[den]`` of an
    :func:`interleaved` result, as :func:`spread`."""
    return spread([a / b for a, b in zip(times[num], times[den], strict=True)])
