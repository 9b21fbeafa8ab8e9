"""PLY files with per-vertex labels (ScanNet's ``*_vh_clean_2.labels.ply``).

Open3D's PLY reader drops vertex properties it does not know, such as
ScanNet's ``ushort label``; plyfile (a small, well-kept library that reads
and writes any PLY property, ASCII or binary of either byte order) does the
parsing here, and this module turns its elements into typed arrays with
errors that name the file.

The writer produces ScanNet's layout: vertex ``x y z`` (float32), ``red
green blue`` (uchar), any further scalar properties with their own dtype
(``alpha`` uchar, ``label`` ushort, ...), then ``face: list uchar int
vertex_indices``. Files are written to a temporary name and renamed, so a
crash never leaves half a file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import plyfile

from ..errors import InputError
from ..io import atomic_path
from ..resources import gib


@dataclass(frozen=True)
class LabelledPoints:
    """Points with colours and integer labels, in the file's world frame.

    Attributes:
        points: (N, 3) float64 positions (metres for ScanNet).
        colors: (N, 3) uint8 RGB, or None.
        labels: (N,) int64 labels (NYU40 ids for ScanNet), or None.
        faces: (M, 3) int64 triangle vertex indices (polygons fan-triangulated), or None.
        properties: every vertex property by name, as stored.
    """

    points: np.ndarray
    colors: np.ndarray | None
    labels: np.ndarray | None
    faces: np.ndarray | None
    properties: dict


def _parse(path: Path) -> plyfile.PlyData:
    """The file's elements; triangles are read as a fixed-length list first
    (fast), any other face list on a second pass."""
    try:
        _check_counts(path)
    except OSError as e:
        raise InputError(path, f"the PLY file cannot be read ({e.strerror})", "check the path") from None
    try:
        with open(path, "rb") as f:
            if f.read(4) != b"ply\n" and not (f.seek(0) or f.read(5) == b"ply\r\n"):
                raise InputError(path, "is not a PLY file (no 'ply' magic line)", "point it at a .ply file")
        for known in ({"face": {"vertex_indices": 3}}, {}):
            try:
                with open(path, "rb") as f:
                    return plyfile.PlyData.read(f, known_list_len=known)
            except plyfile.PlyElementParseError:
                if not known:
                    raise
    except plyfile.PlyHeaderParseError as e:
        raise InputError(path, f"the PLY header is corrupt ({e})", "export the file again") from None
    except (plyfile.PlyElementParseError, ValueError) as e:
        raise InputError(
            path, f"the PLY file's data does not match its header, or is truncated ({e})", "download or export it again"
        ) from None
    raise AssertionError("unreachable")


_SCALAR_BYTES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "float", "int32", "uint32", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


def _check_counts(path: Path) -> None:
    """Refuse a header whose element counts the file cannot hold, before
    plyfile allocates for them: each row of a binary element takes at least
    its fixed-size properties (a list at least its count), each ASCII row at
    least two bytes (a value and a line end)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if end < 0:
        return  # plyfile names what is wrong with the header
    binary, rows, row_bytes = False, 0.0, {}
    name = None
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if len(words) >= 2 and words[0] == "format":
            binary = words[1].startswith("binary")
        elif len(words) >= 3 and words[0] == "element":
            name = words[1]
            try:
                count = int(words[2])
            except ValueError:
                return  # plyfile refuses it
            rows += count
            row_bytes[name] = [count, 0]
        elif len(words) >= 3 and words[0] == "property" and name in row_bytes:
            kind = words[2] if words[1] == "list" else words[1]
            row_bytes[name][1] += _SCALAR_BYTES.get(kind, 1)
    need = sum(c * max(b, 1) for c, b in row_bytes.values()) if binary else 2 * rows
    if need > size:
        counts = ", ".join(f"{c:,} {n}" for n, (c, _) in row_bytes.items())
        raise InputError(
            path,
            f"its header claims {counts} rows, which need at least {need:,.0f} bytes, but the file holds {size:,} "
            f"(loading them would need about {gib(need)} of memory)",
            "the header is corrupt or the file truncated: export it again",
        )


def _triangles(face_lists) -> np.ndarray:
    """Face vertex lists -> (M, 3) int64, polygons split into fans."""
    if isinstance(face_lists, np.ndarray) and face_lists.dtype != object:
        return face_lists.reshape(-1, 3).astype(np.int64)
    tris = [[f[0], f[i], f[i + 1]] for f in face_lists for i in range(1, len(f) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def read_ply(path) -> LabelledPoints:
    """Read a (labelled) PLY point cloud or mesh, keeping every vertex property."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "the PLY file is missing", "check the path")
    ply = _parse(path)
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise InputError(path, "has no vertex element", "point it at a point cloud or mesh")
    vert = ply["vertex"].data
    props = {name: np.asarray(vert[name]) for name in vert.dtype.names or ()}
    for k in ("x", "y", "z"):
        if k not in props:
            raise InputError(path, f"vertices have no {k!r} property", "the file must hold vertex positions")
    points = np.stack([props["x"], props["y"], props["z"]], axis=1).astype(np.float64)
    colors = None
    if all(k in props for k in ("red", "green", "blue")):
        colors = np.stack([props["red"], props["green"], props["blue"]], axis=1).astype(np.uint8)
    labels = props["label"].astype(np.int64) if "label" in props else None
    faces = None
    if "face" in names:
        fdata = ply["face"].data
        key = "vertex_indices" if "vertex_indices" in fdata.dtype.names else fdata.dtype.names[0]
        faces = _triangles(fdata[key])
    return LabelledPoints(points, colors, labels, faces, props)


def write_ply(
    path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    properties: dict | None = None,
    faces: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY point cloud or mesh, atomically.

    Args:
        points: (N, 3) positions, stored as float32 ``x y z``.
        colors: (N, 3) uint8 RGB as ``red green blue``, or None.
        properties: more per-vertex scalars, name -> (N,) array (its dtype is
            kept: uint16 becomes ``ushort``, float32 ``float``, ...).
        faces: (M, 3) triangles as ``list uchar int vertex_indices``, or None.
    Unlike Open3D's writer this accepts an empty cloud.
    """
    n = len(points)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    props = {k: np.asarray(v) for k, v in (properties or {}).items()}
    fields += [(k, v.dtype.newbyteorder("<").str) for k, v in props.items()]
    v = np.empty(n, dtype=np.dtype(fields))
    p = np.asarray(points).reshape(n, 3)
    v["x"], v["y"], v["z"] = p[:, 0], p[:, 1], p[:, 2]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(n, 3)
        v["red"], v["green"], v["blue"] = c[:, 0], c[:, 1], c[:, 2]
    for k, a in props.items():
        v[k] = a
    elements = [plyfile.PlyElement.describe(v, "vertex")]
    if faces is not None:
        fa = np.empty(len(faces), dtype=[("vertex_indices", "<i4", (3,))])
        fa["vertex_indices"] = np.asarray(faces).reshape(-1, 3)
        elements.append(
            plyfile.PlyElement.describe(
                fa, "face", len_types={"vertex_indices": "u1"}, val_types={"vertex_indices": "i4"}
            )
        )
    with atomic_path(Path(path)) as tmp, open(tmp, "wb") as f:
        plyfile.PlyData(elements, text=False, byte_order="<").write(f)


def write_labelled_ply(
    path, points: np.ndarray, colors: np.ndarray, labels: np.ndarray, faces: np.ndarray | None = None
) -> None:
    """Write ScanNet's ``labels.ply`` layout: ``x y z red green blue alpha``
    and a ``ushort label`` per vertex, then the faces."""
    lab = np.asarray(labels)
    if lab.min(initial=0) < 0 or lab.max(initial=0) > 65535:
        raise ValueError("labels must fit an unsigned 16-bit integer")
    alpha = np.full(len(points), 255, np.uint8)
    write_ply(path, points, colors, {"alpha": alpha, "label": lab.astype(np.uint16)}, faces)
