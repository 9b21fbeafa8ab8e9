"""Progress of long jobs on stderr: tqdm's bar on a terminal, short log
lines elsewhere.

On a terminal the bar is tqdm's (rate, elapsed and remaining time, redrawn
in place). When stderr is a file or a pipe (logs, CI, a dataset builder's
worker) tqdm would write a carriage-return stream into the log, so the bar
prints one plain line every ``log_every`` percent instead.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


class Progress:
    """``total`` units of work; ``update`` after each, ``close`` at the end.

    Args:
        total: units of work (steps, frames).
        desc: a short label (``"fit"``).
        stream: where to write (stderr by default).
        log_every: percent between log lines when ``stream`` is not a terminal.
        enabled: False draws nothing.
        initial: units already done (a resumed job).
    """

    def __init__(
        self, total: int, desc: str = "", stream=None, log_every: float = 10.0, enabled: bool = True, initial: int = 0
    ):
        self.total = max(1, int(total))
        self.desc = desc
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.log_every = log_every
        self.enabled = enabled
        self.n = initial
        self.start = time.perf_counter()
        self.postfix = ""
        self._last_logged = -1.0
        self._bar = (
            tqdm(total=self.total, initial=initial, desc=desc, file=self.stream, dynamic_ncols=True, leave=True)
            if enabled and self.tty
            else None
        )

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        self.n += n
        if postfix is not None:
            self.postfix = postfix
        if self._bar is not None:
            if postfix is not None:
                self._bar.set_postfix_str(postfix, refresh=False)
            self._bar.update(n)
        else:
            self._log()

    def _log(self, final: bool = False) -> None:
        if not self.enabled:
            return
        pct = 100.0 * self.n / self.total
        if not final and pct - self._last_logged < self.log_every:
            return
        self._last_logged = pct
        el = time.perf_counter() - self.start
        rate = self.n / el if el > 0 else 0.0
        eta = (self.total - self.n) / rate if rate > 0 else 0.0
        line = f"{self.desc} {self.n}/{self.total} ({pct:5.1f}%) {el:6.1f}s elapsed, {eta:6.1f}s left {self.postfix}"
        self.stream.write(line.rstrip() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        else:
            self._log(final=True)


def progress(items: Iterable[T], total: int | None = None, desc: str = "", enabled: bool = True) -> Iterator[T]:
    """Iterate over ``items`` with a :class:`Progress`."""
    items = list(items) if total is None and not hasattr(items, "__len__") else items
    bar = Progress(total if total is not None else len(items), desc, enabled=enabled)  # type: ignore[arg-type]
    for x in items:
        yield x
        bar.update()
    bar.close()
