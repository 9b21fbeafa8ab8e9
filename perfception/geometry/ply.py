"""PLY files with per-vertex labels (ScanNet's ``*_vh_clean_2.labels.ply``).

Open3D's PLY reader drops unknown vertex properties such as ScanNet's
``ushort label``, so labelled clouds go through this small reader, which
keeps every vertex property. It reads ASCII and binary (little or big
endian) PLY with scalar vertex properties and an optional face list.

The writer produces exactly ScanNet's layout: vertex ``x y z`` (float32),
``red green blue alpha`` (uchar), ``label`` (ushort), then
``face: list uchar int vertex_indices``. Files are written to a temporary
name and renamed, so a crash never leaves half a file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import atomic_path

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: list  # (name, numpy type) or (name, ("list", count_type, item_type))


@dataclass(frozen=True)
class LabelledPoints:
    """Points with colours and integer labels, in the file's world frame.

    Attributes:
        points: (N, 3) float64 positions (metres for ScanNet).
        colors: (N, 3) uint8 RGB, or None.
        labels: (N,) int64 labels (NYU40 ids for ScanNet), or None.
        faces: (M, 3) int64 triangle vertex indices, or None.
        properties: every vertex property by name, as stored.
    """

    points: np.ndarray
    colors: np.ndarray | None
    labels: np.ndarray | None
    faces: np.ndarray | None
    properties: dict


def _parse_header(f, path: Path):
    magic = f.readline()
    if magic.strip() != b"ply":
        raise InputError(path, "is not a PLY file (no 'ply' magic line)", "point it at a .ply file")
    fmt, elements = None, []
    while True:
        line = f.readline()
        if not line:
            raise InputError(path, "the PLY header never ends (no end_header)", "the file is truncated or corrupt")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append(PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise InputError(path, "a PLY property comes before any element", "the header is corrupt")
            if words[1] == "list":
                elements[-1].properties.append((words[4], ("list", _TYPES[words[2]], _TYPES[words[3]])))
            else:
                if words[1] not in _TYPES:
                    raise InputError(path, f"unknown PLY property type {words[1]!r}", "the header is corrupt")
                elements[-1].properties.append((words[2], _TYPES[words[1]]))
        elif words[0] == "end_header":
            break
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(path, f"unsupported PLY format {fmt!r}", "write ascii or binary PLY")
    return fmt, elements


def read_ply(path) -> LabelledPoints:
    """Read a (labelled) PLY point cloud or mesh, keeping every vertex property."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "the PLY file is missing", "check the path")
    with open(path, "rb") as f:
        fmt, elements = _parse_header(f, path)
        data = {}
        if fmt == "ascii":
            tokens = f.read().split()
            pos = 0
            for el in elements:
                rows = []
                for _ in range(el.count):
                    row = []
                    for _, t in el.properties:
                        if isinstance(t, tuple):
                            n = int(tokens[pos])
                            row.append([float(v) for v in tokens[pos + 1 : pos + 1 + n]])
                            pos += 1 + n
                        else:
                            row.append(float(tokens[pos]))
                            pos += 1
                    rows.append(row)
                data[el.name] = (el, rows)
        else:
            end = "<" if fmt == "binary_little_endian" else ">"
            for el in elements:
                data[el.name] = (el, _read_binary_element(f, el, end, path))
    if "vertex" not in data:
        raise InputError(path, "has no vertex element", "point it at a point cloud or mesh")
    el, vert = data["vertex"]
    props = _vertex_props(el, vert)
    for k in ("x", "y", "z"):
        if k not in props:
            raise InputError(path, f"vertices have no {k!r} property", "the file must hold vertex positions")
    points = np.stack([props["x"], props["y"], props["z"]], axis=1).astype(np.float64)
    colors = None
    if all(k in props for k in ("red", "green", "blue")):
        colors = np.stack([props["red"], props["green"], props["blue"]], axis=1).astype(np.uint8)
    labels = props["label"].astype(np.int64) if "label" in props else None
    faces = None
    if "face" in data:
        fel, fdata = data["face"]
        faces = fdata if isinstance(fdata, np.ndarray) else np.array([r[0] for r in fdata], dtype=np.int64)
    return LabelledPoints(points, colors, labels, faces, props)


def _vertex_props(el: PlyElement, vert) -> dict:
    if isinstance(vert, np.ndarray):
        return {name: np.asarray(vert[name]) for name, _ in el.properties}
    arr = np.array(vert, dtype=np.float64).reshape(el.count, len(el.properties))
    return {name: arr[:, i] for i, (name, _) in enumerate(el.properties)}


def _read_binary_element(f, el: PlyElement, end: str, path: Path):
    if not any(isinstance(t, tuple) for _, t in el.properties):
        dt = np.dtype([(n, end + t) for n, t in el.properties])
        buf = f.read(dt.itemsize * el.count)
        if len(buf) != dt.itemsize * el.count:
            raise InputError(
                path, f"the PLY file ends inside its {el.name} data (truncated)", "download or export it again"
            )
        return np.frombuffer(buf, dtype=dt)
    if len(el.properties) == 1:
        _, (_, ct, it) = el.properties[0]
        # Fast path: all faces triangles.
        dt = np.dtype([("n", end + ct), ("v", end + it, (3,))])
        start = f.tell()
        buf = f.read(dt.itemsize * el.count)
        if len(buf) == dt.itemsize * el.count:
            arr = np.frombuffer(buf, dtype=dt)
            if np.all(arr["n"] == 3):
                return arr["v"].astype(np.int64)
        f.seek(start)
    rows = []
    for _ in range(el.count):
        row = []
        for _, t in el.properties:
            if isinstance(t, tuple):
                _, ct, it = t
                n = int(np.frombuffer(f.read(np.dtype(ct).itemsize), dtype=end + ct)[0])
                row.append(np.frombuffer(f.read(np.dtype(it).itemsize * n), dtype=end + it).astype(np.int64).tolist())
            else:
                row.append(float(np.frombuffer(f.read(np.dtype(t).itemsize), dtype=end + t)[0]))
        rows.append(row)
    return rows


_PLY_NAMES = {
    np.dtype(v): k
    for k, v in _TYPES.items()
    if k in ("char", "uchar", "short", "ushort", "int", "uint", "float", "double")
}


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
    path = Path(path)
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
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_PLY_NAMES[np.dtype(t).newbyteorder('=')]} {name}" for name, t in fields]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header += ["end_header"]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(v.tobytes())
        if faces is not None:
            fa = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
            fa["n"] = 3
            fa["v"] = faces
            f.write(fa.tobytes())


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
