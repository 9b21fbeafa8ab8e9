"""How much memory a job may take, checked before it allocates.

Sizes given by the user (a grid resolution, an image size, a batch) or read
from a file (a scene's resolution) are checked against the memory the work
needs before any array is made, so a typo ends in a one-line error that
gives the estimate, not in an allocator's traceback or the kernel's OOM
killer. The available memory is the kernel's ``MemAvailable`` (capped by a
cgroup limit where one is set); ``PERFCEPTION_MEMORY_LIMIT`` (bytes, or with
a K/M/G/T suffix) sets it by hand.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import InputError, PathLike

GIB = 1 << 30


def _parse_bytes(text: str) -> int:
    text = text.strip().upper().rstrip("B")
    scale = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}.get(text[-1:], 1)
    return int(float(text[:-1] if scale > 1 else text) * scale)


def available_memory() -> int:
    """Bytes of memory this process may still take."""
    limit = os.environ.get("PERFCEPTION_MEMORY_LIMIT")
    if limit:
        return _parse_bytes(limit)
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except OSError:
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            return 1 << 62  # unknown: nothing to check against
    for cg in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(cg).read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            avail = min(avail, int(text))
    return avail


def gib(nbytes: float) -> str:
    """``12.3 GiB`` (or MiB below 1 GiB)."""
    return f"{nbytes / GIB:.1f} GiB" if nbytes >= GIB / 10 else f"{nbytes / (1 << 20):.1f} MiB"


def require_memory(nbytes: float, what: str, path: PathLike | None = None, fix: str = "use a smaller size") -> None:
    """Refuse work that needs more memory than is available: an
    :class:`InputError` that says what needs how much."""
    avail = available_memory()
    if nbytes > avail:
        raise InputError(path, f"{what} needs about {gib(nbytes)} of memory; {gib(avail)} is available here", fix)


def cache_dir() -> Path:
    """perfception's cache folder: ``$PERFCEPTION_CACHE``, else
    ``~/.cache/perfception`` (converted releases, LPIPS weights)."""
    return Path(os.environ.get("PERFCEPTION_CACHE", Path.home() / ".cache" / "perfception"))
