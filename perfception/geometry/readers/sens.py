"""ScanNet's raw ``.sens`` container: read lazily, and write (for fixtures).

Layout (little-endian, ScanNet's ``SensorData``)::

    uint32 version (4) | uint64 n, char[n] sensor name
    float32[16] intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth
    int32 color compression (0 raw, 1 png, 2 jpeg), int32 depth compression (0 raw, 1 zlib)
    uint32 color_width, color_height, depth_width, depth_height | float32 depth_shift
    uint64 num_frames, then per frame:
        float32[16] camera_to_world | uint64 timestamp_color, timestamp_depth
        uint64 color_bytes, depth_bytes | color data | depth data (uint16, / depth_shift = metres)

Only frame headers are read when the scene opens; pixels are read by seeking
when a frame is asked for. Registration is as for the export folders: colour
is resized to the depth resolution and the depth intrinsics are used.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ...io import atomic_path
from ..camera import Camera
from ..frame import Frame, FrameFiles
from ..scene import DEPTH_CONVENTION, FrameRecord, Scene
from .common import accept_pose, check_depth
from .image_file import decode_image
from .util import finish_scene

#: the largest image side a .sens header may claim (pixels)
MAX_SIDE = 16384

COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}


@dataclass(frozen=True)
class SensHeader:
    version: int
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: str
    depth_compression: str
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float
    num_frames: int


@dataclass(frozen=True)
class SensFrameSource:
    """Where a frame's bytes lie in the file."""

    color_offset: int
    color_bytes: int
    depth_offset: int
    depth_bytes: int


class _Reader:
    def __init__(self, f, path: Path):
        self.f, self.path = f, path

    def take(self, fmt: str):
        n = struct.calcsize(fmt)
        b = self.f.read(n)
        if len(b) != n:
            raise InputError(
                self.path, "the .sens file ends early (truncated download?)", "download or export it again"
            )
        return struct.unpack(fmt, b)

    def matrix(self) -> np.ndarray:
        return np.array(self.take("<16f"), dtype=np.float64).reshape(4, 4)


def read_header(f, path: Path) -> SensHeader:
    r = _Reader(f, path)
    (version,) = r.take("<I")
    if version != 4:
        raise InputError(
            path,
            f"not a ScanNet .sens file version 4 (version field reads {version})",
            "point the reader at a ScanNet .sens file",
        )
    (n,) = r.take("<Q")
    if n > 4096:
        raise InputError(
            path, "the .sens header is corrupt (sensor-name length is implausible)", "download or export it again"
        )
    name = f.read(n).decode("utf-8", errors="replace")
    ic, ec, idp, ed = r.matrix(), r.matrix(), r.matrix(), r.matrix()
    cc, dc = r.take("<ii")
    cw, ch, dw, dh = r.take("<4I")
    (shift,) = r.take("<f")
    (num,) = r.take("<Q")
    size = Path(path).stat().st_size
    for what, v in (("colour width", cw), ("colour height", ch), ("depth width", dw), ("depth height", dh)):
        if not 0 < v <= MAX_SIDE:
            raise InputError(path, f"the .sens header is corrupt ({what} {v})", "download or export it again")
    if not (np.isfinite(shift) and shift > 0) or num > size // 96:  # each frame has a 96-byte header
        raise InputError(
            path, f"the .sens header is corrupt (depth shift {shift}, {num} frames)", "download or export it again"
        )
    return SensHeader(
        4,
        name,
        ic,
        ec,
        idp,
        ed,
        COLOR_COMPRESSION.get(cc, "unknown"),
        DEPTH_COMPRESSION.get(dc, "unknown"),
        cw,
        ch,
        dw,
        dh,
        float(shift),
        int(num),
    )


def read(path: Path) -> Scene:
    path = Path(path)
    records, skipped = [], []
    with open(path, "rb") as f:
        h = read_header(f, path)
        if h.depth_compression not in ("zlib_ushort", "raw_ushort"):
            raise InputError(
                path,
                f"depth compression {h.depth_compression!r} is not supported",
                "export the scan with zlib depth (ScanNet's default)",
            )
        if h.color_compression not in ("jpeg", "png", "raw"):
            raise InputError(
                path,
                f"colour compression {h.color_compression!r} is not supported",
                "export the scan with JPEG colour (ScanNet's default)",
            )
        K = h.intrinsic_depth
        r = _Reader(f, path)
        size = path.stat().st_size
        for i in range(h.num_frames):
            pose = r.matrix()
            _, _, cb, db = r.take("<QQQQ")
            coff = f.tell()
            if coff + cb + db > size:
                raise InputError(
                    path,
                    f"frame {i} claims more bytes than the file holds (truncated or corrupt)",
                    "download or export it again",
                )
            doff = coff + cb
            f.seek(doff + db)
            name = f"{i:06d}"
            if not accept_pose(pose, path, name, skipped):
                continue
            cam = Camera(h.depth_width, h.depth_height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], pose)
            records.append(
                FrameRecord(name, cam, FrameFiles(color=path, depth=path), True, SensFrameSource(coff, cb, doff, db))
            )
        end = f.tell()
        f.seek(0, 2)
        if f.tell() < end:
            raise InputError(path, "the .sens file ends early (truncated download?)", "download or export it again")

    def loader(index: int, rec: FrameRecord) -> Frame:
        return _load(path, h, index, rec)

    meta = {
        "sensor": h.sensor_name,
        "depth_shift": h.depth_shift,
        "color_size": [h.color_width, h.color_height],
        "depth_units": DEPTH_CONVENTION + f" (stored as uint16 / {h.depth_shift:g})",
        "registration": "colour resized to the depth resolution, depth intrinsics",
    }
    return finish_scene(path, "scannet-sens", records, loader, skipped, meta)


def _load(path: Path, h: SensHeader, index: int, rec: FrameRecord) -> Frame:
    src: SensFrameSource = rec.source
    with open(path, "rb") as f:
        f.seek(src.color_offset)
        cbytes = f.read(src.color_bytes)
        f.seek(src.depth_offset)
        dbytes = f.read(src.depth_bytes)
    if len(cbytes) != src.color_bytes or len(dbytes) != src.depth_bytes:
        raise InputError(path, f"frame {rec.name} is truncated", "download or export the .sens file again")
    if h.color_compression == "raw":
        if len(cbytes) != h.color_width * h.color_height * 3:
            raise InputError(
                path,
                f"frame {rec.name}: raw colour holds {len(cbytes)} bytes for {h.color_width}x{h.color_height}",
                "the file is corrupt; export it again",
            )
        color = np.frombuffer(cbytes, np.uint8).reshape(h.color_height, h.color_width, 3).copy()
    else:
        bgr = decode_image(cbytes, cv2.IMREAD_COLOR, path, f"colour image of frame {rec.name}")
        color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    expect = h.depth_width * h.depth_height * 2
    try:
        # at most one byte more than a frame holds is inflated: a corrupt stream cannot fill memory
        raw = zlib.decompressobj().decompress(dbytes, expect + 1) if h.depth_compression == "zlib_ushort" else dbytes
    except zlib.error:
        raise InputError(
            path, f"frame {rec.name}: the depth data cannot be decompressed", "the file is corrupt; export it again"
        ) from None
    if len(raw) != expect:
        raise InputError(
            path,
            f"frame {rec.name}: depth holds {len(raw)} bytes, expected {expect}",
            "the file is corrupt; export it again",
        )
    depth = np.frombuffer(raw, np.uint16).reshape(h.depth_height, h.depth_width).astype(np.float32) / h.depth_shift
    check_depth(depth, path)
    if color.shape[:2] != depth.shape:
        color = cv2.resize(color, (h.depth_width, h.depth_height), interpolation=cv2.INTER_AREA)
    return Frame(index, rec.name, rec.camera, color, depth, files=rec.files)


def write(
    path: Path,
    colors: Iterable[np.ndarray],
    depths_m: Iterable[np.ndarray],
    c2ws: Iterable[np.ndarray],
    K_color: np.ndarray,
    K_depth: np.ndarray,
    depth_shift: float = 1000.0,
    sensor_name: str = "perfception-synthetic",
    jpeg_quality: int = 95,
    color_format: str = "jpeg",
) -> None:
    """Write frames as a ScanNet ``.sens`` v4 file (JPEG or PNG colour, zlib depth).

    ``colors`` are (H, W, 3) uint8 RGB; ``depths_m`` (h, w) float metres;
    ``c2ws`` 4x4 camera-to-world in OpenCV axes; K are 3x3 or 4x4.
    """
    colors, depths, poses = list(colors), list(depths_m), list(c2ws)
    if not (len(colors) == len(depths) == len(poses)) or not colors:
        raise ValueError("write_sens needs as many colours, depths and poses, and at least one frame")

    def k4(K):
        m = np.eye(4)
        K = np.asarray(K, dtype=np.float64)
        m[: K.shape[0], : K.shape[1]] = K[:4, :4] if K.shape == (4, 4) else K
        return m

    ch, cw = colors[0].shape[:2]
    dh, dw = depths[0].shape
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        name = sensor_name.encode()
        f.write(struct.pack("<IQ", 4, len(name)) + name)
        for m in (k4(K_color), np.eye(4), k4(K_depth), np.eye(4)):
            f.write(struct.pack("<16f", *m.astype(np.float32).ravel()))
        f.write(struct.pack("<ii", 2 if color_format == "jpeg" else 1, 1))
        f.write(struct.pack("<4If", cw, ch, dw, dh, depth_shift))
        f.write(struct.pack("<Q", len(colors)))
        for i, (c, d, p) in enumerate(zip(colors, depths, poses)):
            bgr = cv2.cvtColor(c, cv2.COLOR_RGB2BGR)
            if color_format == "jpeg":
                ok, enc = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            else:
                ok, enc = cv2.imencode(".png", bgr)
            cbytes = enc.tobytes()
            draw = np.clip(np.round(np.nan_to_num(np.asarray(d, dtype=np.float64)) * depth_shift), 0, 65535).astype(
                "<u2"
            )
            dbytes = zlib.compress(draw.tobytes())
            f.write(struct.pack("<16f", *np.asarray(p, dtype=np.float32).ravel()))
            f.write(struct.pack("<QQQQ", i, i, len(cbytes), len(dbytes)))
            f.write(cbytes)
            f.write(dbytes)
        f.write(struct.pack("<Q", 0))  # no IMU frames


def find_sens(root: Path) -> Path | None:
    """The .sens file a folder holds (or the path itself if it is one)."""
    root = Path(root)
    if root.is_file() and root.suffix == ".sens":
        return root
    if root.is_dir():
        found = sorted(root.glob("*.sens"))
        if len(found) > 1:
            raise InputError(root, f"the folder holds {len(found)} .sens files", "point the reader at one of them")
        return found[0] if found else None
    return None
