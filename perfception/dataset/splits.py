"""Which scenes a run trains on and which it is scored on.

Every training program trains on the ``train`` split and is scored on
``val`` unless told otherwise (``--split``); ``test`` is scored once, at the
end, by asking for it. The splits of a dataset come from, first to last:

1. a split file the user gives (``--split-file``): JSON
   ``{"train": [...], "val": [...], "test": [...]}`` of scene names, or a
   folder holding ScanNet's ``scannetv2_{train,val,test}.txt``;
2. the dataset's own: every scene of a builder's ``dataset.json`` with a
   ``split`` (the manifest's column);
3. ScanNet's official lists (``scannetv2_train.txt`` / ``scannetv2_val.txt``
   / ``scannetv2_test.txt``) beside the ScanNet root given with
   ``--scannet`` (in it, in its ``Tasks/Benchmark``, or beside it);
4. otherwise a seeded 80/10/10 split, each scene placed by a hash of its
   name and the seed (adding scenes never moves the others), with at least
   one scene in val and in test once there are 3.

Names match a scene's name, or its ScanNet id (``scene0000_00``) when both
have one, so ``plenoxel_scannet_scene0000_00`` is ``scene0000_00`` of the
official lists. A scene listed in two splits is refused, naming it; scenes
a split file or list does not name are in no split.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..io import read_json, read_text

SPLITS = ("train", "val", "test")
#: every scene, whatever its split (``--split all``)
ALL = "all"
FRACTIONS = (0.8, 0.1, 0.1)
SCANNET_ID = re.compile(r"scene\d{4}_\d{2}")
SCANNET_LISTS = {s: f"scannetv2_{s}.txt" for s in SPLITS}
FILE_FIX = 'give a JSON object {"train": [...], "val": [...], "test": [...]} of scene names'


def scene_key(name: str) -> str:
    """What a split names a scene by: its ScanNet id if it has one, else its name."""
    m = SCANNET_ID.search(name)
    return m.group(0) if m else name


@dataclass(frozen=True)
class Splits:
    """Scene names per split (``members``) and where they came from (``source``, for messages and records)."""

    members: Mapping[str, tuple[str, ...]]
    source: str

    def names(self, split: str) -> set[str]:
        """The scene keys of ``split`` (:data:`ALL`: of every split)."""
        if split == ALL:
            return {n for s in SPLITS for n in self.members.get(s, ())}
        if split not in SPLITS:
            raise ValueError(f"split is one of {', '.join(SPLITS)} or {ALL}, not {split!r}")
        return set(self.members.get(split, ()))

    def pick(self, names: Sequence[str], split: str) -> list[int]:
        """Indices of the ``names`` in ``split``, in their order."""
        keep = self.names(split)
        return [i for i, n in enumerate(names) if scene_key(n) in keep]

    def to_json(self) -> dict:
        return {"source": self.source, "splits": {s: list(self.members.get(s, ())) for s in SPLITS}}


def check_disjoint(members: Mapping[str, Iterable[str]], where: Path | None) -> dict[str, tuple[str, ...]]:
    """The members keyed by :func:`scene_key`, sorted, after refusing a scene that is in two splits."""
    seen: dict[str, str] = {}
    out = {}
    for split in SPLITS:
        keys = []
        for name in members.get(split, ()):
            if not isinstance(name, str):
                raise InputError(where, f"its {split} list holds {name!r}, not a scene name", FILE_FIX)
            k = scene_key(name)
            if k in seen and seen[k] != split:
                raise InputError(
                    where, f"scene {name!r} is in both the {seen[k]} and the {split} split", "keep each scene in one"
                )
            seen[k] = split
            keys.append(k)
        out[split] = tuple(sorted(set(keys)))
    return out


def read_split_file(path: Path) -> Splits:
    """A user's split file (JSON, also ``{"splits": {...}}`` as runs record
    them) or a folder of ScanNet's lists."""
    path = Path(path)
    if path.is_dir():
        lists = scannet_lists(path, deep=False)
        if lists is None:
            raise InputError(path, "holds no scannetv2_train.txt / scannetv2_val.txt", FILE_FIX)
        return lists
    data = read_json(path, "split file", FILE_FIX)
    if isinstance(data, dict) and isinstance(data.get("splits"), dict):
        data = data["splits"]
    if not isinstance(data, dict) or not set(data) & set(SPLITS) or not set(data) <= set(SPLITS):
        raise InputError(path, "is not an object of train / val / test lists", FILE_FIX)
    bad = [k for k, v in data.items() if not isinstance(v, list)]
    if bad:
        raise InputError(path, f"its {bad[0]} entry is not a list of scene names", FILE_FIX)
    return Splits(check_disjoint(data, path), f"split file {path}")


def read_scannet_lists(root: Path, deep: bool = True) -> tuple[dict[str, list[str]], Path | None]:
    """The ScanNet split lists found (``scannetv2_{train,val,test}.txt``, each
    a scene id per line) in the first place that has any: ``root``, and with
    ``deep`` its ``Tasks/Benchmark`` and the folder beside it; and that place."""
    root = Path(root)
    places = [root, root / "Tasks" / "Benchmark", root.parent] if deep else [root]
    for place in places:
        files = {s: place / f for s, f in SCANNET_LISTS.items() if (place / f).is_file()}
        if files:
            fix = "one ScanNet scene id (sceneXXXX_XX) per line"
            return {
                s: [line.strip() for line in read_text(f, "ScanNet split list", fix).splitlines() if line.strip()]
                for s, f in files.items()
            }, place
    return {}, None


def scannet_lists(root: Path, deep: bool = True) -> Splits | None:
    """ScanNet's official splits (:func:`read_scannet_lists`; train and val
    both needed), or None."""
    members, where = read_scannet_lists(root, deep)
    if "train" not in members or "val" not in members:
        return None
    return Splits(check_disjoint(members, where), f"ScanNet's official lists in {where}")


def seeded_splits(names: Sequence[str], seed: int = 0) -> Splits:
    """The 80/10/10 split of the module docstring (item 4)."""
    keys = sorted({scene_key(n) for n in names})

    def u(k: str) -> float:
        return zlib.crc32(f"{seed}:{k}".encode()) / 2**32

    members: dict[str, list[str]] = {s: [] for s in SPLITS}
    for k in keys:
        x = u(k)
        members["test" if x < FRACTIONS[2] else "val" if x < FRACTIONS[2] + FRACTIONS[1] else "train"].append(k)
    # small datasets: the lowest draws fill an empty val or test from train
    for split in ("test", "val"):
        if len(keys) >= 3 and not members[split]:
            k = min(members["train"], key=u)
            members["train"].remove(k)
            members[split].append(k)
    return Splits({s: tuple(sorted(v)) for s, v in members.items()}, f"a seeded 80/10/10 split (seed {seed})")


def resolve_splits(
    names: Sequence[str],
    own: Sequence[str | None] | None = None,
    split_file: Path | None = None,
    scannet: Path | None = None,
    seed: int = 0,
    where: Path | None = None,
) -> Splits:
    """The splits of scenes ``names`` (their own splits ``own``, if any), by
    the order of the module docstring."""
    if split_file is not None:
        return read_split_file(split_file)
    if own is not None and len(names) and all(s in SPLITS for s in own):
        members = {s: [n for n, o in zip(names, own, strict=True) if o == s] for s in SPLITS}
        return Splits(check_disjoint(members, where), f"the dataset's own splits ({where})")
    if scannet is not None:
        lists = scannet_lists(scannet)
        if lists is not None:
            return lists
    return seeded_splits(names, seed)


def refuse_training_scenes(scored: Iterable[str], trained: Iterable[str], where: Path, split: str) -> None:
    """Refuse scoring scenes a model was trained on (``--allow-training-scenes`` skips this)."""
    both = sorted({scene_key(n) for n in scored} & {scene_key(n) for n in trained})
    if both:
        raise InputError(
            where,
            f"the model was trained on {len(both)} of the scenes in the {split} split ({', '.join(both[:3])}"
            f"{', ...' if len(both) > 3 else ''}): scores there say nothing about new scenes",
            "score another split (--split val or test), or pass --allow-training-scenes to score them anyway",
        )


def add_split_arguments(parser, command: str) -> None:
    """``--split`` (train: default train; eval: val), ``--split-file`` and,
    for eval, ``--allow-training-scenes`` on a training program's ``parser``."""
    parser.add_argument(
        "--split",
        choices=(*SPLITS, ALL),
        default="train" if command == "train" else "val",
        help=f"the scenes to {command} on (default: %(default)s; all: every scene, whatever its split)",
    )
    parser.add_argument(
        "--split-file",
        default=None,
        metavar="FILE",
        help='the splits: JSON {"train": [...], "val": [...], "test": [...]} of scene names, or a folder '
        "of ScanNet's scannetv2_*.txt (default: the dataset's own, ScanNet's official lists beside "
        "--scannet, else a seeded 80/10/10 split)",
    )
    if command == "eval":
        parser.add_argument(
            "--allow-training-scenes", action="store_true", help="score scenes the model was trained on"
        )
