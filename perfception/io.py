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
:mod:`perfception.run.folder`'s.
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

_FULL = (errno.ENOSPC, errno.EDQUOT)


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
    os.replace(tmp, path)
    if durable:
        fsync_folder(path.parent)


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
                raise DiskFullError(path) from None
            seen = seen.__cause__ or seen.__context__
        raise


@contextmanager
def atomic_file(path, durable: bool = True) -> Iterator[IO[bytes]]:
    """A binary file object that becomes ``path`` when the block succeeds
    (see the module docstring); on an exception ``path`` is untouched."""
    path = Path(path)
    with _full_disk_named(path):
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        tmp = Path(name)
        try:
            with os.fdopen(fd, "wb") as f:
                yield f
                f.flush()
                if durable:
                    os.fsync(f.fileno())
            _finish(tmp, path, durable)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


@contextmanager
def atomic_path(path, durable: bool = True) -> Iterator[Path]:
    """A fresh temporary file's path (made by mkstemp, so it is ours) that is
    renamed onto ``path`` when the block succeeds; for writers that take only
    a file name (Open3D's). Prefer :func:`atomic_file`."""
    path = Path(path)
    with _full_disk_named(path):
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        try:
            yield tmp
            if durable:
                with open(tmp, "rb+") as f:
                    os.fsync(f.fileno())
            _finish(tmp, path, durable)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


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


def read_npz(
    path,
    what: str,
    fix: str,
    fmt: str | None = None,
    versions: tuple[int, ...] = (),
    required: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, read safely.

    Each member's header (shape, dtype) is read before anything is
    decompressed: object arrays are refused (they would unpickle), and the
    arrays' total size must fit in memory, so a damaged or crafted file that
    claims terabytes is refused in one line instead of exhausting memory.
    With ``fmt`` the file's ``format`` must be it and its ``format_version``
    one of ``versions``; ``required`` keys must be there. Every failure is an
    :class:`~perfception.errors.InputError` naming the file, saying it is a
    ``what`` that cannot be used, and ``fix``."""
    import zipfile

    from .errors import InputError
    from .resources import require_memory

    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"the {what} is missing", fix)
    try:
        total = 0
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as f:
                    major, _ = np.lib.format.read_magic(f)
                    header = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                    shape, _, dtype = header(f)
                if dtype.hasobject:
                    raise InputError(path, f"{info.filename} holds Python objects, which a {what} never does", fix)
                total += int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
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
        version = int(data["format_version"]) if "format_version" in data else None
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
