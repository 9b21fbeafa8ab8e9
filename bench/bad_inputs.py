#!/usr/bin/env python3
"""Every bad and hostile input of the catalogue (``testkit/bad_inputs.py``)
through the real programs, each in a process of its own as a user would run
it, and how they ended.

    python bench/bad_inputs.py [--json] [--keep DIR]

A case is *clean* when it ends with the status the catalogue gives and one
``error:`` line matching its pattern (or, for the cases that must work, the
output expected), prints no traceback, runs no pickled payload and changes no
file outside its ``--out``. Counted apart: ``tracebacks`` (a Python traceback,
or a crash: exit 134/139), ``accepted`` (a case to refuse that exited 0),
``payload_ran``, ``user_files_lost`` (files outside ``--out``, or already
inside it, changed or gone) and ``over_memory_bound`` (a run whose peak
resident memory passed :data:`MEMORY_BOUND`: a size from the input that was
allocated before it was checked). The tests run the same catalogue in-process.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, emit

sys.path.insert(0, str(REPO))

from testkit.bad_inputs import CASES, make_samples, run_case  # noqa: E402

#: the most memory one case may take: a program's imports and a tiny fit take
#: under 1 GiB; a size taken from the input and allocated unchecked takes more
MEMORY_BOUND = 2 << 30


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--keep", type=Path, help="work in this folder and keep it (default: a temporary one)")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="bad-inputs."))
    start = time.perf_counter()
    samples = make_samples(root / "samples")
    counts = {
        "cases": 0,
        "clean": 0,
        "tracebacks": 0,
        "accepted": 0,
        "payload_ran": 0,
        "user_files_lost": 0,
        "over_memory_bound": 0,
    }
    peaks = []
    rows, lines = [], []
    for i, case in enumerate(CASES):
        out = run_case(case, samples, root / f"case{i:02d}", in_process=False)
        problems = out.problems(case)
        if out.peak_bytes is not None and out.peak_bytes > MEMORY_BOUND:
            problems.append(
                f"peak memory {out.peak_bytes / 2**30:.1f} GiB, over the {MEMORY_BOUND / 2**30:.0f} GiB bound"
            )
            counts["over_memory_bound"] += 1
        peaks.append(out.peak_bytes or 0)
        counts["cases"] += 1
        counts["clean"] += not problems
        counts["tracebacks"] += out.traceback
        counts["accepted"] += case.exit_code != 0 and out.exit_code == 0
        counts["payload_ran"] += out.payload_ran
        counts["user_files_lost"] += bool(out.changed)
        last = next((ln for ln in reversed(out.stderr.splitlines()) if "error:" in ln), "")
        rows.append(
            {
                "case": case.name,
                "program": case.program,
                "exit": out.exit_code,
                "clean": not problems,
                "problems": problems,
                "error": last,
                "peak_mib": round((out.peak_bytes or 0) / 2**20),
            }
        )
        lines.append(
            f"{'ok ' if not problems else 'BAD'} {case.program:<16} exit {out.exit_code}  {case.name}"
            + (f"  <- {'; '.join(problems)}" if problems else "")
        )
    counts["seconds"] = round(time.perf_counter() - start, 1)
    counts["peak_mib_max"] = round(max(peaks, default=0) / 2**20)
    counts["memory_bound_mib"] = MEMORY_BOUND >> 20
    lines.append(
        f"\n{counts['clean']} of {counts['cases']} cases clean; tracebacks {counts['tracebacks']}, accepted "
        f"{counts['accepted']}, "
        f"payload ran {counts['payload_ran']}, user files lost {counts['user_files_lost']}, over the memory bound "
        f"{counts['over_memory_bound']} (largest peak {counts['peak_mib_max']} MiB) ({counts['seconds']} s)"
    )
    emit({**counts, "rows": rows}, args.json, lines)
    if args.json:  # a case that is not clean is said on stderr too (bench/report.py shows it when the bench fails)
        for line in lines:
            if line.startswith("BAD"):
                print(line, file=sys.stderr)
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)
    return 0 if counts["clean"] == counts["cases"] else 1


if __name__ == "__main__":
    sys.exit(main())
