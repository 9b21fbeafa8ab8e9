"""Writing files so that a crash, a full disk or a planted link never leaves
half of one, or replaces a file that is not the target.

Every file goes to a fresh temporary file beside its target, created by
:func:`tempfile.mkstemp` (``O_CREAT | O_EXCL`` at a random name, so a link
planted at a predictable name cannot redirect the write), is flushed and
``fsync``-ed, renamed onto the target (atomic on POSIX file systems) and the
folder ``fsync``-ed, so that after a power cut the target is either the old
file or the new one (``durable``; bulk images pass ``durable=False``). On any
error the temporary file is removed and the target is left as it was; a full
disk is a :class:`~perfception.errors.DiskFullError` naming the device and
the file.

Folders (the ownership marker, replacing a whole output folder) are
:mod:`perfception.run.folder`'s. Inside an output folder a program claimed,
every write here is checked and recorded by its guard
(:mod:`perfception.run.output`): a file the folder's record does not list is
never replaced, and a link inside the folder is never written through.
"""

from __future__ import annotations

import errno
import json
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from .errors import DiskFullError

_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)

#: what checks and records writes into output folders (see :func:`set_write_guard`)
_GUARD: Any = None


def set_write_guard(guard: Any) -> None:
    """Install the object whose ``before_write(path, append)``,
    ``written(path, append)``, ``before_folder(path)``, ``before_remove(path)``
    and ``removed(path)`` are called around every write here
    (:class:`perfception.run.output.Guard`)."""
    global _GUARD
    _GUARD = guard


def check_write(path: Path, append: bool = False) -> None:
    """Refuse a write the output folder's guard refuses (see the module docstring)."""
    if _GUARD is not None:
        _GUARD.before_write(path, append)


def record_write(path: Path, append: bool = False) -> None:
    """Record a file written (or opened to append) in its output folder."""
    if _GUARD is not None:
        _GUARD.written(path, append)


def _file_mode() -> int:
    """The permissions an ordinary ``open`` would give a new file (mkstemp's are private)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def fsync_folder(folder) -> None:
    """Make a rename or a new entry in ``folder`` durable (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _finish(tmp: Path, path: Path, durable: bool) -> None:
    os.chmod(tmp, _file_mode())
    if _GUARD is not None:
        _GUARD.replacing(path, os.lstat(tmp).st_size)
    os.replace(tmp, path)
    if durable:
        fsync_folder(path.parent)
    record_write(path)


def _file_size_limit() -> int | None:
    """The process's file-size limit in bytes (``ulimit -f``), None when unlimited."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else int(soft)


@contextmanager
def _full_disk_named(path: Path) -> Iterator[None]:
    """A write that failed because the disk is full (anywhere in the error's
    chain: torch's writer raises its own error over the ``OSError``) becomes
    one :class:`DiskFullError`."""
    try:
        yield
    except Exception as e:
        seen = e
        while seen is not None:
            if isinstance(seen, OSError) and seen.errno in _FULL:
                raise DiskFullError(path, limit=_file_size_limit() if seen.errno == errno.EFBIG else None) from None
            seen = seen.__cause__ or seen.__context__
        limit = _file_size_limit()
        if limit is not None and isinstance(e, RuntimeError) and "unexpected pos" in str(e):
            # torch's zip writer reports a short write as "unexpected pos": under a
            # file-size limit that is the limit (the kernel said EFBIG to it)
            raise DiskFullError(path, limit=limit) from None
        raise


@contextmanager
def _temporary_beside(path: Path, durable: bool) -> Iterator[tuple[int, Path]]:
    """An open descriptor and the path of a fresh temporary file beside
    ``path`` (mkstemp, so it is ours), renamed onto ``path`` when the block
    succeeds and removed when it fails; a full disk is named."""
    check_write(path)
    with _full_disk_named(path):
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        tmp = Path(name)
        try:
            yield fd, tmp
            _finish(tmp, path, durable)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


@contextmanager
def atomic_file(path, durable: bool = True) -> Iterator[IO[bytes]]:
    """A binary file object that becomes ``path`` when the block succeeds
    (see the module docstring); on an exception ``path`` is untouched."""
    with _temporary_beside(Path(path), durable) as (fd, _), os.fdopen(fd, "wb") as f:
        yield f
        f.flush()
        if durable:
            os.fsync(f.fileno())


@contextmanager
def atomic_path(path, durable: bool = True) -> Iterator[Path]:
    """A fresh temporary file's path (made by mkstemp, so it is ours) that is
    renamed onto ``path`` when the block succeeds; for writers that take only
    a file name (Open3D's). Prefer :func:`atomic_file`."""
    with _temporary_beside(Path(path), durable) as (fd, tmp):
        os.close(fd)
        yield tmp
        if durable:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())


@contextmanager
def append_file(path) -> Iterator[IO[str]]:
    """A log opened for appending lines (``train_log.jsonl``, ``status.jsonl``):
    created when absent, never through a link (``O_NOFOLLOW``), and recorded
    in its output folder as a file that grows."""
    path = Path(path)
    check_write(path, append=True)
    with _full_disk_named(path):
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, _file_mode())
        with os.fdopen(fd, "a", encoding="utf-8") as f:
            record_write(path, append=True)
            yield f


def check_writes(paths) -> None:
    """Refuse now what writing any of ``paths`` would refuse (a file of
    someone else's in the way, a link): a run that writes many files says so
    before the first one, so nothing of an earlier run is lost to a refusal."""
    if _GUARD is not None:
        _GUARD.preflight(paths)


def make_folder(path) -> Path:
    """``mkdir -p path`` inside an output folder: a link on the way that leads
    out of the folder is refused, never followed."""
    path = Path(path)
    if _GUARD is not None:
        _GUARD.before_folder(path)
    path.mkdir(parents=True, exist_ok=True)
    return path


def copy_file(src, dst, durable: bool = False) -> Path:
    """Copy ``src`` onto ``dst`` through a temporary file and a rename (a
    link at ``dst`` is replaced, never written through)."""
    import shutil

    with open(src, "rb") as fin, atomic_file(dst, durable) as fout:
        shutil.copyfileobj(fin, fout, 1 << 20)
    return Path(dst)


def remove_file(path) -> None:
    """Remove a file of an output folder (only one its record lists)."""
    path = Path(path)
    if not os.path.lexists(path):
        return
    if _GUARD is not None:
        _GUARD.before_remove(path)
    path.unlink()
    if _GUARD is not None:
        _GUARD.removed(path)


def write_bytes_atomic(path, data: bytes, durable: bool = True) -> None:
    with atomic_file(path, durable) as f:
        f.write(data)


def write_text_atomic(path, text: str, durable: bool = True) -> None:
    write_bytes_atomic(path, text.encode(), durable)


def json_text(data: Any, indent: int | None = 1) -> str:
    """``data`` as strict JSON (numpy scalars and arrays, paths and tuples
    converted). NaN and infinity are refused (JSON has neither): a
    ``ValueError`` names where the value sits (``metrics.per_view[3].psnr``)."""
    try:
        return json.dumps(data, indent=indent, default=_json_default, allow_nan=False)
    except ValueError:
        where = _non_finite_at(data, "")
        if where is None:
            raise
        raise ValueError(f"{where or 'the value'} is not a finite number: JSON cannot hold it") from None


def _non_finite_at(data: Any, where: str) -> str | None:
    if isinstance(data, (float, np.floating)):
        return None if math.isfinite(data) else where
    if isinstance(data, np.ndarray):
        return None if data.dtype.kind not in "fc" or np.all(np.isfinite(data)) else where
    if isinstance(data, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in data.items())
    elif isinstance(data, (list, tuple)):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(data))
    else:
        return None
    for w, v in items:
        found = _non_finite_at(v, w)
        if found is not None:
            return found
    return None


def write_json_atomic(path, data: Any, durable: bool = True) -> None:
    write_text_atomic(path, json_text(data) + "\n", durable)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} as JSON")


def savez_atomic(path, compressed: bool = True, **arrays) -> None:
    """``np.savez(_compressed)`` to a temporary file, then rename (durable)."""
    with atomic_file(path) as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)


#: an .npz whose members inflate past this many bytes ...
MAX_INFLATE_BYTES = 256 << 20
#: ... at more than this ratio to its size on disk is refused unread (real
#: arrays of floats and indices compress a few times, not hundreds)
MAX_INFLATE_RATIO = 200


def read_text(path, what: str, fix: str) -> str:
    """A text file's contents, decoded as UTF-8 (with or without the byte-order
    mark Windows tools write). Missing, unreadable or not UTF-8 (a manifest
    saved as cp1252) is an :class:`~perfception.errors.InputError` naming the
    file, saying what the encoding was expected to be and where it broke."""
    from .errors import InputError

    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, f"the {what} is missing", fix) from None
    except IsADirectoryError:
        raise InputError(path, f"is a folder, not the {what}", fix) from None
    except OSError as e:
        raise InputError(path, f"the {what} cannot be read ({e.strerror})", fix) from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise InputError(
            path,
            f"the {what} is not UTF-8 text (byte 0x{raw[e.start]:02x} on line {line}; it may be saved as cp1252 "
            "or Latin-1)",
            f"save it as UTF-8 (with or without a BOM); {fix}",
        ) from None


def read_json(path, what: str, fix: str, kind: type | tuple[type, ...] = dict) -> Any:
    """A JSON file's value (see :func:`read_text` for the encoding), which must
    be a ``kind`` (an object by default). A truncated or malformed file, or one
    of another kind, is an :class:`~perfception.errors.InputError` naming the
    file and the line and column where the JSON breaks."""
    from .errors import InputError

    path = Path(path)
    text = read_text(path, what, fix)
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(
            path, f"the {what} is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})", fix
        ) from None
    except RecursionError:
        raise InputError(path, f"the {what} nests too deeply to be read", fix) from None
    if not isinstance(value, kind):
        names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        expected = {"dict": "an object", "list": "a list"}.get(names, names)
        raise InputError(path, f"the {what} is {type(value).__name__}, not {expected}", fix)
    return value


def json_field(
    data: dict, key: str, kind: type | tuple[type, ...], path, what: str, fix: str, default: Any = ...
) -> Any:
    """``data[key]``, which must be a ``kind`` (bool is no number here), or the
    one-line error naming the file and the field; ``default`` when absent."""
    from .errors import InputError

    if key not in data:
        if default is ...:
            raise InputError(path, f"the {what} has no {key!r}", fix)
        return default
    value = data[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise InputError(path, f"the {what}'s {key!r} is {type(value).__name__} {value!r:.40}, not {names}", fix)
    return value


_KIND_NAMES = {"iu": "int", "u": "unsigned int", "f": "float", "iuf": "number", "US": "string", "b": "bool"}


def _check_field(path, name: str, dtype: np.dtype, shape: tuple, fields: dict, what: str, fix: str) -> None:
    import fnmatch

    from .errors import InputError

    spec = next((v for k, v in fields.items() if fnmatch.fnmatchcase(name, k)), None)
    if spec is None:
        return
    kinds, ndim = spec
    if dtype.kind in kinds and len(shape) == ndim:
        return
    kind = _KIND_NAMES.get(kinds, kinds)
    expected = f"one {kind}" if ndim == 0 else f"a {ndim}-d array of {kind}s"
    raise InputError(path, f"the {what}'s {name!r} is a {dtype} array of shape {tuple(shape)}, not {expected}", fix)


def npz_scalar(data: dict, key: str, kind: str, path, what: str, fix: str):
    """A scalar member of an ``.npz`` (``kind``: ``"int"``, ``"float"`` or
    ``"str"``): an array of any other shape or dtype (a ``resolution`` stored
    as a list) is the one-line error naming the file and the member."""
    from .errors import InputError

    a = data[key]
    ok = a.ndim == 0 or a.size == 1 and a.ndim == 1
    dtype_ok = {"int": a.dtype.kind in "iu", "float": a.dtype.kind in "iuf", "str": a.dtype.kind in "US"}[kind]
    if not ok or not dtype_ok:
        raise InputError(path, f"the {what}'s {key!r} is a {a.dtype} array of shape {a.shape}, not one {kind}", fix)
    v = a.reshape(()).item()
    return {"int": int, "float": float, "str": str}[kind](v)


def read_npz(
    path,
    what: str,
    fix: str,
    fmt: str | None = None,
    versions: tuple[int, ...] = (),
    required: tuple[str, ...] = (),
    fields: dict[str, tuple[str, int]] | None = None,
) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, read safely.

    Each member's header (shape, dtype) is read before anything is
    decompressed: object arrays are refused (they would unpickle), and the
    arrays' total size must fit in memory, so a damaged or crafted file that
    claims terabytes is refused in one line instead of exhausting memory.
    With ``fmt`` the file's ``format`` must be it and its ``format_version``
    one of ``versions``; ``required`` keys must be there. Every failure is an
    :class:`~perfception.errors.InputError` naming the file, saying it is a
    ``what`` that cannot be used, and ``fix``. ``fields`` maps member names
    (``fnmatch`` patterns: ``"*_c2w"``) to the dtype kinds they may have
    (``"iu"``, ``"f"``, ``"US"``; numpy's ``dtype.kind`` letters) and their
    number of dimensions; each member is checked from its header, before it
    is read."""
    import zipfile

    from .errors import InputError
    from .resources import gib, require_memory

    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"the {what} is missing", fix)
    try:
        total = inflated = 0
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as f:
                    major, _ = np.lib.format.read_magic(f)
                    header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                    shape, _, dtype = header(f)
                    header_bytes = f.tell()
                if dtype.hasobject:
                    raise InputError(path, f"{info.filename} holds Python objects, which a {what} never does", fix)
                if fields:
                    _check_field(path, info.filename[: -len(".npy")], dtype, shape, fields, what, fix)
                claimed = float(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                if claimed > info.file_size - header_bytes:  # the zip directory says what the member inflates to
                    raise InputError(
                        path,
                        f"{path.name}'s arrays needs about {gib(claimed)} of memory by the header of {info.filename}, "
                        f"which holds {max(info.file_size - header_bytes, 0):,} bytes (a damaged or crafted {what})",
                        fix,
                    )
                total += claimed
                inflated += info.file_size
        on_disk = path.stat().st_size
        if inflated > max(MAX_INFLATE_BYTES, MAX_INFLATE_RATIO * on_disk):
            require_memory(inflated, f"{path.name}'s arrays", path, fix)  # the figure first, when it does not fit
            raise InputError(
                path,
                f"its arrays inflate {on_disk:,} bytes to {inflated:,} ({inflated / max(on_disk, 1):,.0f}:1; "
                f"a {what} is at most {MAX_INFLATE_RATIO}:1 above {MAX_INFLATE_BYTES >> 20} MiB): a decompression "
                f"bomb or a damaged file; {path.name}'s arrays needs about {gib(inflated)} of memory",
                fix,
            )
        require_memory(total, f"{path.name}'s arrays", path, fix)
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except InputError:
        raise
    except Exception as e:  # zipfile/npy errors: truncated, or not an npz at all
        raise InputError(path, f"cannot be read as a {what} ({type(e).__name__}: {e})", fix) from None
    if fmt is not None:
        if str(data.get("format", "")) != fmt:
            raise InputError(path, f"is not a {what}", fix)
        version = npz_scalar(data, "format_version", "int", path, what, fix) if "format_version" in data else None
        if version not in versions:
            readable = ", ".join(map(str, versions))
            raise InputError(
                path,
                f"has format version {version}; this perfception reads version {readable}",
                f"read it with the perfception that wrote it, or {fix}",
            )
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(path, f"lacks {', '.join(missing)}", fix)
    return data


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A float image in [0, 1] (any shape) -> uint8, rounded, clipped."""
    return np.round(np.clip(np.asarray(image, np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


def write_image(path, image: np.ndarray, durable: bool = False, jpeg_quality: int = 95) -> Path:
    """Write an image in the format its suffix names (``.png``, ``.jpg``):
    ``image`` (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA, uint8 or uint16
    (floats in [0, 1] are converted with :func:`to_uint8`). Not durable by
    default: renders come by the hundred and are remade."""
    import cv2

    path = Path(path)
    img = np.asarray(image)
    if img.dtype.kind == "f":
        img = to_uint8(img)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix or ".png", img, params)
    if not ok:
        raise ValueError(f"{path}: OpenCV cannot encode a {img.dtype} image of shape {img.shape} this way")
    write_bytes_atomic(path, buf.tobytes(), durable)
    return path


@contextmanager
def png_figure(path, figsize: tuple[float, float], dpi: int = 100):
    """A matplotlib ``(figure, axes)`` written to ``path`` as a PNG (through
    :func:`atomic_file`) when the block ends. Its texts are plain: a ``$`` in a
    name is a dollar sign, never the start of mathtext (which would fail on
    an unbalanced one). Drawn with the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with matplotlib.rc_context({"text.parse_math": False}):
        fig, ax = plt.subplots(figsize=figsize, dpi=dpi)
        try:
            yield fig, ax
            fig.tight_layout()
            with atomic_file(path) as f:
                fig.savefig(f, format="png")
        finally:
            plt.close(fig)
