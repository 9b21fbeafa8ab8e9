"""What a dataset is built from: one :class:`SceneEntry` per capture, read
from a manifest file (CSV or JSON lines) or discovered under a data set root
(ScanNet, CO3D, or any folder of captures the readers recognise).

A manifest row has ``id``, ``path`` and ``kind`` and optionally ``label``,
``split``, ``preset`` and reader options (``format``, ``depth_encoding``,
``color_intrinsics`` as ``fx,fy,cx,cy``, ``sequence``, ``nerf_split``).
Relative paths are relative to the manifest's folder. Bad rows (a missing
path, an unknown kind or column, a repeated id) are errors that name the
file and the row.
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from ..errors import InputError
from ..geometry.readers import SourceConfig, detect_format
from ..geometry.readers.co3d import ANNOTATIONS as CO3D_ANNOTATIONS
from ..io import read_text
from .splits import SPLITS, read_scannet_lists


@dataclass(frozen=True)
class Kind:
    """How one kind of capture is converted.

    Attributes:
        name: the manifest's ``kind``.
        depth_init: RGB-D captures start the fit from the depth-init stage's
            occupancy grid (PeRFception-ScanNet); the others from a dense cube.
        object_centric: an object seen from around it: the fit has the
            background model and the scene gets random-pose renders.
        preset: the fit preset it takes unless the build or the row says otherwise.
        formats: the reader formats it covers (the first is the default).
    """

    name: str
    depth_init: bool
    object_centric: bool
    preset: str
    formats: tuple[str, ...]


KINDS = {
    "scannet": Kind("scannet", True, False, "scannet", ("scannet", "scannet-sens")),
    "rgbd": Kind("rgbd", True, False, "scannet", ("7scenes", "tum")),
    "co3d": Kind("co3d", False, True, "co3d", ("co3d",)),
    "nerf": Kind("nerf", False, True, "object-quick", ("nerf",)),
}
#: reader format -> kind (for discovery)
KIND_OF_FORMAT = {fmt: k.name for k in KINDS.values() for fmt in k.formats}
COLUMNS = (
    "id",
    "path",
    "kind",
    "label",
    "split",
    "preset",
    "format",
    "depth_encoding",
    "color_intrinsics",
    "sequence",
    "nerf_split",
)
_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]*$")
#: the id rule in words, for messages
ID_RULE = "letters, digits and _ . + - (not starting with . or -; no spaces or slashes)"


def id_problem(sid) -> str | None:
    """Why ``sid`` cannot name a scene folder ``scenes/<id>``, or None. Every
    id passes this rule however it arrives (a manifest row, discovery, or
    read back from a dataset's own files), so none can name a path outside
    the dataset."""
    if not isinstance(sid, str) or not _ID.match(sid) or len(sid) > 200:
        return f"scene id {sid!r} is not a folder name"
    return None


@dataclass(frozen=True)
class SceneEntry:
    """One capture of the dataset.

    Attributes:
        id: the scene's name in the dataset (its folder ``scenes/<id>``):
            letters, digits and ``_.+-``.
        kind: scannet, rgbd, co3d or nerf (see :data:`KINDS`).
        source: where the capture is and how to read it.
        label: the class (CO3D: the category), or None.
        split: train, val or test, or None (the classification work splits).
        preset: the fit preset, or None for the build's preset of the kind.
    """

    id: str
    kind: str
    source: SourceConfig
    label: str | None = None
    split: str | None = None
    preset: str | None = None

    def __post_init__(self):
        problem = id_problem(self.id)
        if problem is not None:
            raise InputError(self.source.path, problem, f"give it an id of {ID_RULE}")

    @property
    def path(self) -> Path:
        return Path(self.source.path)

    @property
    def spec(self) -> Kind:
        return KINDS[self.kind]

    def to_json(self) -> dict:
        s = self.source
        return {
            "id": self.id,
            "path": str(s.path),
            "kind": self.kind,
            "label": self.label,
            "split": self.split,
            "preset": self.preset,
            "format": s.format,
            "depth_encoding": s.depth_encoding,
            "color_intrinsics": list(s.color_intrinsics) if s.color_intrinsics else None,
            "sequence": s.sequence,
            "nerf_split": s.split,
        }

    @classmethod
    def from_json(cls, row: dict, where: str = "manifest", base: Path | None = None) -> SceneEntry:
        return entry_from_row(row, where, base or Path("."), check_path=False)


def entry_from_row(row: dict, where: str, base: Path, check_path: bool = True) -> SceneEntry:
    """A :class:`SceneEntry` from one manifest row (strings or JSON values);
    ``where`` names the row in errors (``manifest.csv row 3``)."""
    file, _, rowname = where.partition(" ")
    rowname = rowname or "a row"

    def bad(problem: str, fix: str) -> InputError:
        return InputError(file, f"{rowname}: {problem}", fix)

    row = {k.strip(): (v.strip() if isinstance(v, str) else v) for k, v in row.items() if k is not None}
    row = {k: v for k, v in row.items() if v not in ("", None)}
    unknown = sorted(set(row) - set(COLUMNS))
    if unknown:
        raise bad(f"unknown column {', '.join(unknown)}", f"use the columns {', '.join(COLUMNS)}")
    for col in ("id", "path", "kind"):
        if col not in row:
            raise bad(f"has no {col}", "every row needs id, path and kind")
    sid, kind = str(row["id"]), str(row["kind"])
    if id_problem(sid) is not None:
        raise bad(f"id {sid!r} is not a folder name", f"use {ID_RULE}")
    if kind not in KINDS:
        raise bad(f"unknown kind {kind!r} (id {sid})", f"use one of {', '.join(KINDS)}")
    path = Path(str(row["path"])).expanduser()
    if not path.is_absolute():
        path = base / path
    if check_path and not path.exists():
        raise bad(f"path {path} does not exist (id {sid})", "fix the path or remove the row")
    split = row.get("split")
    if split is not None and split not in SPLITS:
        raise bad(f"split {split!r} (id {sid})", f"use {', '.join(SPLITS)} or leave it empty")
    fmt = row.get("format")
    if fmt is not None and fmt not in KINDS[kind].formats:
        raise bad(f"format {fmt!r} is not one of kind {kind}'s", f"use {', '.join(KINDS[kind].formats)}")
    intr = row.get("color_intrinsics")
    if isinstance(intr, str):
        try:
            intr = tuple(float(x) for x in intr.replace(";", ",").split(","))
        except ValueError:
            raise bad(f"color_intrinsics {intr!r} are not numbers", "give fx,fy,cx,cy") from None
    try:
        source = SourceConfig(
            path,
            format=fmt,
            depth_encoding=row.get("depth_encoding", "mm"),
            color_intrinsics=tuple(intr) if intr is not None else None,
            split=row.get("nerf_split"),
            sequence=row.get("sequence"),
        )
    except (InputError, ValueError) as e:
        raise bad(str(e).rstrip("."), "fix the reader option") from None
    label = row.get("label")
    preset = row.get("preset")
    if preset is not None:
        from ..radiance.presets import PRESETS

        if preset not in PRESETS:
            raise bad(f"unknown preset {preset!r} (id {sid})", f"use one of {', '.join(sorted(PRESETS))}")
    return SceneEntry(sid, kind, source, None if label is None else str(label), split, preset)


def check_unique(entries: Sequence[SceneEntry], where: Sequence[str]) -> None:
    """Refuse a repeated id, naming both rows."""
    seen: dict[str, str] = {}
    for e, w in zip(entries, where):
        if e.id in seen:
            file, _, rowname = w.partition(" ")
            raise InputError(
                file,
                f"{rowname}: id {e.id!r} is already used by {seen[e.id]}",
                "give every scene its own id",
            )
        seen[e.id] = w.partition(" ")[2] or w


def read_manifest(path, check_paths: bool = True) -> list[SceneEntry]:
    """The entries of a CSV (header row) or JSON-lines manifest (``.jsonl`` /
    ``.json``); blank lines and lines starting with ``#`` are skipped.
    ``check_paths`` refuses a row whose capture does not exist."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "the manifest does not exist", "pass a CSV or JSON-lines file")
    lines = read_text(path, "manifest", "save it as UTF-8 text: a CSV or JSON-lines file").splitlines()
    numbered = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    rows: list[tuple[int, dict]] = []
    if path.suffix.lower() in (".jsonl", ".json", ".ndjson"):
        for n, ln in numbered:
            try:
                row = json.loads(ln)
            except json.JSONDecodeError as e:
                raise InputError(path, f"line {n} is not JSON ({e.msg})", "write one JSON object per line") from None
            if not isinstance(row, dict):
                raise InputError(path, f"line {n} is not a JSON object", "write one object per line")
            rows.append((n, row))
    else:
        if not numbered:
            raise InputError(path, "the manifest is empty", "write a header row id,path,kind,... and one row per scene")
        reader = csv.DictReader([ln for _, ln in numbered])
        for (n, _), row in zip(numbered[1:], reader):
            if None in row:
                raise InputError(path, f"line {n} has more fields than the header", "quote values that hold commas")
            rows.append((n, row))
    if not rows:
        raise InputError(path, "the manifest lists no scene", "add one row per scene")
    where = [f"{path} line {n}" for n, _ in rows]
    entries = [entry_from_row(row, w, path.parent, check_paths) for (_, row), w in zip(rows, where)]
    check_unique(entries, where)
    return entries


def write_manifest(path, entries: Iterable[SceneEntry]) -> None:
    """A JSON-lines manifest of ``entries`` (what the builder keeps of a run's input)."""
    from ..io import write_text_atomic

    write_text_atomic(path, "".join(json.dumps(e.to_json()) + "\n" for e in entries))


def discover_scannet(root) -> list[SceneEntry]:
    """Every ``scans/sceneXXXX_XX`` (an export folder or one holding a
    ``.sens``) or ``sceneXXXX_XX.sens`` under a ScanNet root (or the root's
    own ``scene*`` folders). Splits come from ``scannetv2_{train,val,test}.txt``
    where the root has them."""
    root = _root(root, "ScanNet")
    base = root / "scans" if (root / "scans").is_dir() else root
    found = sorted(p for p in base.glob("scene*") if p.is_dir() or p.suffix == ".sens")
    lists, _ = read_scannet_lists(root, deep=True)
    splits = {name: s for s, names in lists.items() for name in names}
    entries = [
        SceneEntry(p.stem if p.suffix == ".sens" else p.name, "scannet", SourceConfig(p), split=splits.get(p.stem))
        for p in found
    ]
    return _nonempty(entries, root, "no scans/scene* folder or scene*.sens file")


def discover_co3d(root, categories: Sequence[str] | None = None) -> list[SceneEntry]:
    """Every sequence of every category (or of ``categories``) under a CO3D
    root (``<category>/frame_annotations.jgz`` and ``<category>/<sequence>/``);
    the category is the label and ``<category>_<sequence>`` the id."""
    root = _root(root, "CO3D")
    cats = sorted(p for p in root.iterdir() if p.is_dir() and (p / CO3D_ANNOTATIONS).is_file())
    if categories:
        names = {p.name for p in cats}
        missing = [c for c in categories if c not in names]
        if missing:
            raise InputError(
                root,
                f"has no category {', '.join(missing)}",
                f"choose from {', '.join(sorted(names)) or '(none found)'}",
            )
        cats = [p for p in cats if p.name in set(categories)]
    entries = []
    for cat in cats:
        for seq in sorted(p for p in cat.iterdir() if p.is_dir() and (p / "images").is_dir()):
            entries.append(
                SceneEntry(f"{cat.name}_{seq.name}", "co3d", SourceConfig(seq, format="co3d"), label=cat.name)
            )
    return _nonempty(entries, root, f"no <category>/{CO3D_ANNOTATIONS} with sequence folders")


def discover_folders(root, max_depth: int = 3) -> list[SceneEntry]:
    """Every capture folder the readers recognise under ``root`` (at most
    ``max_depth`` levels down; a recognised folder is not searched further).
    The id is the path below ``root`` with ``/`` as ``_``."""
    root = _root(root, "capture")
    entries: list[SceneEntry] = []

    def visit(folder: Path, depth: int) -> None:
        for p in sorted(folder.iterdir()):
            if p.name.startswith(".") or not (p.is_dir() or p.suffix == ".sens"):
                continue
            fmt = _format_or_none(p)
            if fmt == "co3d" and (p / CO3D_ANNOTATIONS).is_file():
                entries.extend(
                    replace(e, id=_folder_id(root, p.parent / e.id)) for e in discover_co3d(p.parent, [p.name])
                )
            elif fmt is not None:
                entries.append(SceneEntry(_folder_id(root, p), KIND_OF_FORMAT[fmt], SourceConfig(p, format=fmt)))
            elif p.is_dir() and depth < max_depth:
                visit(p, depth + 1)

    visit(root, 1)
    return _nonempty(entries, root, "no capture folder any reader recognises")


def _format_or_none(p: Path) -> str | None:
    try:
        return detect_format(p)
    except InputError:
        return None


def _folder_id(root: Path, p: Path) -> str:
    rel = p.relative_to(root).with_suffix("") if p.suffix == ".sens" else p.relative_to(root)
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", "_".join(rel.parts))


def _root(root, what: str) -> Path:
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, f"the {what} root is not a folder", "pass the data set's top folder")
    return root


def _nonempty(entries: list[SceneEntry], root: Path, what: str) -> list[SceneEntry]:
    if not entries:
        raise InputError(root, f"holds {what}", "check the root folder")
    check_unique(entries, [f"{root} {e.path}" for e in entries])
    return entries


def select_shard(entries: Sequence[SceneEntry], shard: tuple[int, int] | None) -> list[SceneEntry]:
    """Every ``n``-th entry from the ``i``-th (``shard = (i, n)``, 0 <= i < n),
    so that job-array tasks share the work without overlap."""
    if shard is None:
        return list(entries)
    i, n = shard
    return list(entries[i::n])


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"I/N"`` -> ``(I, N)``; ``I`` counts from 0.

    >>> parse_shard("1/4")
    (1, 4)
    """
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not m or int(m.group(2)) < 1 or int(m.group(1)) >= int(m.group(2)):
        raise InputError(None, f"${{shard}} {text}: not I/N with 0 <= I < N", "give for example ${shard} 0/4 ... 3/4")
    return int(m.group(1)), int(m.group(2))
