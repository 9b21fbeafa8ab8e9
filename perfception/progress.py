"""A dependency-free progress bar for long jobs (stderr).

On a terminal it redraws one line; elsewhere (logs, CI) it prints a line
every ``log_every`` percent so logs stay short.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


class Progress:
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

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        self.n += n
        if postfix is not None:
            self.postfix = postfix
        self._draw()

    def _draw(self, final: bool = False) -> None:
        if not self.enabled:
            return
        pct = 100.0 * self.n / self.total
        el = time.perf_counter() - self.start
        rate = self.n / el if el > 0 else 0.0
        eta = (self.total - self.n) / rate if rate > 0 else 0.0
        line = f"{self.desc} {self.n}/{self.total} ({pct:5.1f}%) {el:6.1f}s elapsed, {eta:6.1f}s left {self.postfix}"
        if self.tty:
            self.stream.write("\r" + line[:160].ljust(100))
            if final:
                self.stream.write("\n")
        elif final or pct - self._last_logged >= self.log_every:
            self._last_logged = pct
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        self._draw(final=True)


def progress(items: Iterable[T], total: int | None = None, desc: str = "", enabled: bool = True) -> Iterator[T]:
    items = list(items) if total is None and not hasattr(items, "__len__") else items
    bar = Progress(total if total is not None else len(items), desc, enabled=enabled)  # type: ignore[arg-type]
    for x in items:
        yield x
        bar.update()
    bar.close()
