"""Train/val/test splits of a classification dataset, per class, written
once to ``splits.json`` and reused by every run (the 2D and 3D runs share
it, as in the paper).

When every scene of the dataset has a split (the manifest's ``split``
column), those are the splits; otherwise each class is split 80/10/10 with
a fixed seed (at least one scene in each part, so a class needs 3).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...dataset.splits import FRACTIONS, SPLITS
from ...errors import InputError
from ...io import read_json, write_json_atomic


def make_splits(
    ids: Sequence[str], labels: Sequence[str | None], seed: int = 0, given: Sequence[str | None] | None = None
) -> dict:
    """``{"train": [...], "val": [...], "test": [...]}`` of scene ids (see the
    module docstring). ``given`` are the scenes' own splits, if any."""
    if len(ids) != len(labels):
        raise ValueError("one label per scene")
    missing = [i for i, lab in zip(ids, labels) if lab is None]
    if missing:
        raise InputError(
            None,
            f"{len(missing)} scene(s) have no label ({', '.join(missing[:5])})",
            "give every scene a label (the manifest's label column, or labels.csv)",
        )
    if given is not None and all(g in SPLITS for g in given):
        out = {s: [i for i, g in zip(ids, given) if g == s] for s in SPLITS}
        return out
    by_class: dict = {}
    for i, lab in zip(ids, labels):
        by_class.setdefault(lab, []).append(i)
    out = {s: [] for s in SPLITS}
    for lab in sorted(by_class):
        members = sorted(by_class[lab])
        n = len(members)
        if n < 3:
            raise InputError(
                None,
                f"class {lab!r} has {n} scene(s); an 80/10/10 split needs at least 3",
                "add scenes of that class or drop it from the dataset",
            )
        # each class's order depends only on the seed and its own name
        rng = np.random.default_rng([seed, zlib.crc32(lab.encode())])
        order = [members[k] for k in rng.permutation(n)]
        n_val = max(1, round(FRACTIONS[1] * n))
        n_test = max(1, round(FRACTIONS[2] * n))
        out["test"] += order[:n_test]
        out["val"] += order[n_test : n_test + n_val]
        out["train"] += order[n_test + n_val :]
    return {s: sorted(v) for s, v in out.items()}


def load_or_make_splits(path: Path, ids, labels, seed: int = 0, given=None) -> dict:
    """The splits in ``path`` if it exists (checked against the dataset),
    else new ones written there."""
    path = Path(path)
    if path.is_file():
        data = read_json(path, "splits file", "delete it to split again")
        splits = data.get("splits")
        if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
            raise InputError(path, "the splits file has no 'splits' object of lists", "delete it to split again")
        have = {i for s in SPLITS for i in splits.get(s, [])}
        if have != set(ids):
            raise InputError(
                path,
                f"splits {len(have)} scenes but the dataset has {len(ids)} (it changed since)",
                "delete splits.json to split the dataset again",
            )
        return {s: list(splits.get(s, [])) for s in SPLITS}
    splits = make_splits(ids, labels, seed, given)
    write_json_atomic(path, {"seed": seed, "fractions": FRACTIONS, "splits": splits})
    return splits
