"""``DATASET/status.jsonl``: one JSON line per finished attempt at a scene,
appended by any number of builders (shards, a driver and its retries) at once.

Each line is written with one ``write`` on a file opened for appending,
under an exclusive ``flock``: lines from concurrent writers never interleave.
A line cut short by a kill (the only way to get one) is skipped when read,
and the next writer starts on a fresh line, so it never swallows a record.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..io import check_write, make_folder, record_write

#: what an attempt can end as
STATES = ("done", "rejected", "defective", "failed")


@dataclass(frozen=True)
class StatusRecord:
    """One finished attempt.

    Attributes:
        id: the scene id.
        state: done (in the dataset), rejected (the quality gate's reason),
            defective (the reader's or the depth init's reason) or failed (an
            error; retried only with ``--retry-failed``).
        reason: one line saying why (empty when done).
        seconds: the attempt's wall time.
        metrics: the figures the gate looked at and the stats use (PSNR,
            SSIM, frames, bytes, ...).
        time: when it was written (Unix seconds).
        host: the machine that ran it.
    """

    id: str
    state: str
    reason: str = ""
    seconds: float = 0.0
    metrics: dict = field(default_factory=dict)
    time: float = 0.0
    host: str = ""

    def __post_init__(self):
        if self.state not in STATES:
            raise ValueError(f"unknown state {self.state!r}")


class StatusLog:
    """The status file of a dataset folder."""

    def __init__(self, path):
        self.path = Path(path)

    def append(self, record: StatusRecord) -> StatusRecord:
        """Append ``record`` (stamped with the time and host) as one line."""
        rec = StatusRecord(
            **{**asdict(record), "time": record.time or time.time(), "host": record.host or socket.gethostname()}
        )
        data = (json.dumps(asdict(rec), default=_plain) + "\n").encode()
        make_folder(self.path.parent)
        check_write(self.path, append=True)
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        record_write(self.path, append=True)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":
                data = b"\n" + data  # the last writer was killed mid-line
            while data:
                data = data[os.write(fd, data) :]
            os.fsync(fd)
        finally:
            os.close(fd)  # closing releases the lock
        return rec

    def read(self) -> list[StatusRecord]:
        """Every complete record, in the order written."""
        if not self.path.is_file():
            return []
        from ..errors import InputError
        from .manifest import id_problem

        records = []
        for n, line in enumerate(self.path.read_text(errors="replace").splitlines(), start=1):
            try:
                rec = StatusRecord(**json.loads(line))
            except (json.JSONDecodeError, TypeError, ValueError):
                continue  # a line cut short by a kill
            if (problem := id_problem(rec.id)) is not None:
                raise InputError(self.path, f"line {n}: {problem}", "delete the line (the builder never writes one)")
            records.append(rec)
        return records

    def latest(self) -> dict[str, StatusRecord]:
        """Each scene's last record."""
        return {r.id: r for r in self.read()}


def _plain(o):
    if hasattr(o, "item"):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} in a status line")
