"""Hypothesis strategies that mutate real files, and the property every
reader must hold on them: it returns, or raises one
:class:`~perfception.errors.InputError`, and never takes more memory than a
bound (numpy's allocations, traced by :mod:`tracemalloc`, with the memory
the readers may plan for limited to the same bound)."""

from __future__ import annotations

import io
import json
import os
import tempfile
import tracemalloc
import zipfile
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from perfception.errors import InputError

#: what one read may take (the readers are told the machine has this much)
MEMORY_BOUND = 256 << 20

#: few examples (the suite's time is bounded), no deadline (the first read compiles nothing but warms caches)
FUZZ = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True, database=None
)

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**15), 10**15)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=8,
)

dtypes = st.sampled_from(["|b1", "|i1", "<i4", "<i8", "<u8", "<f2", "<f4", "<f8", "<c8", "<U3", "|S2"])


def _array(dtype: str, shape: tuple, fill: int) -> np.ndarray:
    dt = np.dtype(dtype)
    if dt.kind in "US":
        return np.full(shape, "ab", dtype=dt)
    return np.full(shape, fill, dtype=np.int64).astype(dt)  # -1 wraps in unsigned types, as a damaged file's would


arrays = st.builds(
    _array,
    dtypes,
    hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
    st.sampled_from([0, 1, 7, -1, 255]),
)


@st.composite
def mutated_bytes(draw, data: bytes) -> bytes:
    """``data`` truncated, or with a few bytes overwritten, inserted or removed."""
    kind = draw(st.sampled_from(["truncate", "flip", "insert", "delete"]))
    n = len(data)
    if kind == "truncate":
        return data[: draw(st.integers(0, max(n - 1, 0)))]
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, max(len(out) - 1, 0)))
        if kind == "flip" and out:
            out[i] = draw(st.integers(0, 255))
        elif kind == "insert":
            out[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif out:
            del out[i : i + draw(st.integers(1, 16))]
    return bytes(out)


def _paths(value, here=()):
    yield here
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*here, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*here, i))


@st.composite
def mutated_json(draw, value):
    """``value`` (a parsed JSON document) with one value somewhere replaced by
    any JSON value, or one key or item removed."""
    value = json.loads(json.dumps(value))
    paths = [p for p in _paths(value) if p]
    if not paths:
        return draw(json_values)
    path = draw(st.sampled_from(paths))
    parent = value
    for k in path[:-1]:
        parent = parent[k]
    if draw(st.booleans()):
        parent[path[-1]] = draw(json_values)
    elif isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent.pop(path[-1])
    return value


@st.composite
def mutated_npz(draw, path: Path) -> bytes:
    """The ``.npz`` at ``path`` with one member replaced by an array of any
    dtype and small shape, removed, or its stored bytes mutated."""
    with np.load(path, allow_pickle=False) as z:
        members = {k: z[k] for k in z.files}
    key = draw(st.sampled_from(sorted(members)))
    kind = draw(st.sampled_from(["replace", "remove", "bytes"]))
    if kind == "replace":
        members[key] = draw(arrays)
    elif kind == "remove":
        del members[key]
    buf = io.BytesIO()
    np.savez_compressed(buf, **members)
    data = buf.getvalue()
    return draw(mutated_bytes(data)) if kind == "bytes" else data


@contextmanager
def bounded_memory(bound: int = MEMORY_BOUND):
    """Tell the readers the machine has ``bound`` bytes and trace what numpy takes."""
    old = os.environ.get("PERFCEPTION_MEMORY_LIMIT")
    os.environ["PERFCEPTION_MEMORY_LIMIT"] = str(bound)
    tracemalloc.start()
    try:
        yield
        _, peak = tracemalloc.get_traced_memory()
        assert peak < bound, f"the read took {peak / 2**20:.0f} MiB"
    finally:
        tracemalloc.stop()
        if old is None:
            os.environ.pop("PERFCEPTION_MEMORY_LIMIT", None)
        else:
            os.environ["PERFCEPTION_MEMORY_LIMIT"] = old


def reads_or_refuses(read: Callable[[], object]) -> str:
    """Run ``read``: it must return, or raise one InputError (whose message
    names a path and fits on one line); anything else fails the property."""
    with bounded_memory():
        try:
            read()
        except InputError as e:
            text = str(e)
            assert "\n" not in text, text
            return "refused"
    return "read"


@contextmanager
def scratch() -> Path:
    with tempfile.TemporaryDirectory(prefix="mutation.") as d:
        yield Path(d)


@contextmanager
def scratch_copy(folder: Path) -> Path:
    """A fresh copy of ``folder`` (same name) for one example to mutate, removed after it."""
    import shutil

    with scratch() as d:
        yield shutil.copytree(folder, d / folder.name)


def copy_zip_members(src: Path) -> dict:
    with zipfile.ZipFile(src) as z:
        return {i.filename: z.read(i) for i in z.infolist()}
