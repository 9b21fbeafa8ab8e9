"""A training run's ``train_log.jsonl``: one JSON object per iteration."""

from __future__ import annotations

import json
from pathlib import Path

from ..io import write_text_atomic


def keep_log_until(path: Path, iteration: int) -> None:
    """Keep the log lines up to the checkpoint's ``iteration``: a run killed
    after it logged later iterations (or in the middle of a line) repeats
    them on resume, and each iteration must appear once."""
    path = Path(path)
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and entry.get("iteration", iteration + 1) <= iteration:
            kept.append(line)
    write_text_atomic(path, "".join(k + "\n" for k in kept))
