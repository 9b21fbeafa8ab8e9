"""keep_freed_memory: a loop's repeated large allocations stop faulting pages in."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from perfception.learn import allocator

# In children: the setting is process-wide and would change every later test's memory.
CHILD = """
import resource, sys, torch
from perfception.learn.allocator import keep_freed_memory

applied = keep_freed_memory() if sys.argv[1] == "keep" else None

def faults(n):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(n):
        torch.ones(8 << 20)  # 32 MiB, every page written, then freed
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults(12)  # the heap grows until its free blocks hold the block (and its alignment)
print(applied, faults(8))
"""


def _child(mode: str) -> tuple:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True).stdout.split()
    return out[0], int(out[1])


@pytest.mark.slow
@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's malloc options only"
)
def test_kept_memory_is_reused_without_faulting_its_pages_again():
    _, default = _child("default")
    applied, kept = _child("keep")
    assert applied == "True"
    # Unmapped on free, each 32 MiB block faults in again (8,192 pages, fewer with huge pages).
    assert default > 8 * 100
    assert kept * 10 < default


def test_elsewhere_it_changes_nothing_and_says_so(monkeypatch):
    monkeypatch.setattr(allocator, "_kept", False)
    monkeypatch.setattr(allocator.platform, "system", lambda: "Darwin")
    assert allocator.keep_freed_memory() is False
    assert allocator._kept is False
