"""Decoding image files, refusing the ones that are cut short.

OpenCV decodes what it can of a truncated JPEG, prints "Premature end of
JPEG file" on stderr and returns an image with a grey band; nothing tells
the caller. So before decoding, JPEG and PNG files are walked marker by
marker (chunk by chunk) up to their end marker (EOI, IEND): a file that
ends first is truncated. Other formats are left to the decoder.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TRUNCATED = "is truncated (the file ends before its end-of-image marker)"


def _jpeg_problem(data: bytes) -> str | None:
    n = len(data)
    i = 2
    while True:
        j = data.find(b"\xff", i)  # bytes between segments are tolerated, as libjpeg does
        if j < 0:
            return _TRUNCATED
        i = j
        while i < n and data[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            return _TRUNCATED
        marker = data[i]
        i += 1
        if marker == 0xD9:  # EOI
            return None
        if marker == 0x01 or 0xD0 <= marker <= 0xD7 or marker == 0x00:  # no length field
            continue
        if i + 2 > n:
            return _TRUNCATED
        length = (data[i] << 8) | data[i + 1]
        if length < 2:
            return f"has a broken JPEG segment at byte {i}"
        i += length
        if i > n:
            return _TRUNCATED
        if marker == 0xDA:  # start of scan: entropy-coded data up to the next real marker
            while True:
                j = data.find(b"\xff", i)
                if j < 0 or j + 1 >= n:
                    return _TRUNCATED
                nxt = data[j + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:  # stuffed byte or restart marker
                    i = j + 2
                    continue
                i = j
                break


def _png_problem(data: bytes) -> str | None:
    i, n = len(_PNG_SIGNATURE), len(data)
    while i + 8 <= n:
        length = int.from_bytes(data[i : i + 4], "big")
        kind = data[i + 4 : i + 8]
        i += 12 + length
        if i > n:
            return _TRUNCATED
        if kind == b"IEND":
            return None
    return _TRUNCATED


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame header,
    read without decoding; None for other formats or a header not found."""
    if data[:8] == _PNG_SIGNATURE and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"\xff\xd8":
        i, n = 2, len(data)
        while i + 9 < n:
            if data[i] != 0xFF:
                i += 1
                continue
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            length = (data[i + 2] << 8) | data[i + 3]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
                return (data[i + 7] << 8) | data[i + 8], (data[i + 5] << 8) | data[i + 6]
            i += 2 + length
    return None


def image_problem(data: bytes) -> str | None:
    """Why an encoded JPEG or PNG is incomplete, or None (also for other formats)."""
    if data[:2] == b"\xff\xd8":
        return _jpeg_problem(data)
    if data[:8] == _PNG_SIGNATURE:
        return _png_problem(data)
    return None


def decode_image(data: bytes, flags: int, source: Path, what: str) -> np.ndarray:
    """Decode an encoded image held in memory (``what`` from ``source``, which
    error messages name); refuses a truncated or undecodable one."""
    if not data:
        raise InputError(
            source, f"the {what} is empty (0 bytes)", "re-export or replace this file (or delete the frame)"
        )
    problem = image_problem(data)
    if problem is not None:
        raise InputError(source, f"the {what} {problem}", "re-export or replace this file (or delete the frame)")
    size = image_size(data)
    if size is not None:
        from ...resources import require_memory

        require_memory(size[0] * size[1] * 8, f"the {what} ({size[0]}x{size[1]} pixels)", source, "use a smaller image")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        img = None
    if img is None or img.size == 0:
        raise InputError(source, f"the {what} cannot be decoded (empty or corrupt)", "re-export or replace this file")
    return img


def read_image(path: Path, what: str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """An image file as stored (OpenCV's channel order), complete or refused."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"the {what} cannot be read ({e.strerror})", "check the file's permissions") from None
    return decode_image(data, flags, path, what)
