"""A scene: ordered frames that are read from disk only when asked for.

A reader builds a :class:`Scene` from a folder: one :class:`FrameRecord` per
usable frame (its camera and its files, no pixels), the frames it skipped and
why, and a loader that turns a record into a :class:`~.frame.Frame`. A
1,500-frame scan therefore costs a few hundred kilobytes until frames are read.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Camera
from .frame import Frame, FrameFiles

#: The convention every reader delivers (stated in ``Scene.metadata``).
POSE_CONVENTION = "camera-to-world, OpenCV camera axes (x right, y down, z forward)"
DEPTH_CONVENTION = "float32 z-depth in metres, 0 = invalid"


@dataclass(frozen=True)
class FrameRecord:
    """What a reader knows about a frame before reading its pixels.

    ``source`` is reader-specific (a depth decoding, byte offsets, ...), read
    only by the scene's loader.
    """

    name: str
    camera: Camera
    files: FrameFiles = field(default_factory=FrameFiles)
    has_depth: bool = False
    source: Any = None


def evenly_spaced(n: int, k: int) -> list:
    """Indices of at most ``k`` of ``n`` frames, evenly spread, in order (all
    of them when ``n <= k``): the frame selection of every stage."""
    if n <= k:
        return list(range(n))
    return sorted(set(np.round(np.linspace(0, n - 1, k)).astype(int).tolist()))


#: Kinds of skipped frame, for counting (``SkippedFrame.kind``).
SKIP_MISSING = "missing_file"
SKIP_BAD_POSE = "bad_pose"
SKIP_BLURRY = "blurry"
SKIP_NO_DEPTH = "no_depth"
SKIP_IMAGE_SIZE = "image_size"
SKIP_FAR_CAMERA = "far_camera"
SKIP_DUPLICATE_POSE = "duplicate_pose"
SKIP_DUPLICATE_FRAME = "duplicate_frame"


@dataclass(frozen=True)
class SkippedFrame:
    """A frame left out by a reader or a stage, and why.

    ``kind`` is one of the ``SKIP_*`` constants; ``reason`` is for people.
    """

    name: str
    reason: str
    kind: str = SKIP_MISSING


FrameLoader = Callable[[int, FrameRecord], Frame]


@dataclass(eq=False)
class Scene(Sequence[Frame]):
    """Ordered, lazily read frames of one capture.

    Attributes:
        root: the folder (or file) it was read from.
        format: the detected format (``scannet``, ``scannet-sens``, ``7scenes``,
            ``nerf``, ``co3d``, ``tum``).
        records: one per usable frame, in capture order.
        loader: reads a record's images; ``scene[i]`` calls it.
        skipped: frames left out (missing image, invalid pose, ...).
        metadata: format details, always with ``pose_convention`` and, for
            RGB-D formats, ``depth_units``.
    """

    root: Path
    format: str
    records: list[FrameRecord]
    loader: FrameLoader
    skipped: list[SkippedFrame] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.metadata.setdefault("pose_convention", POSE_CONVENTION)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range for a scene of {len(self)} frames")
        return self.loader(i, self.records[i])

    def select(self, indices: Sequence[int], skipped: Sequence[SkippedFrame] = ()) -> Scene:
        """The scene with only the frames at ``indices`` (in that order), the
        others recorded in ``skipped`` added to its skipped frames."""
        return Scene(
            self.root,
            self.format,
            [self.records[int(i)] for i in indices],
            self.loader,
            [*self.skipped, *skipped],
            dict(self.metadata),
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def iter_frames(
        self, indices: Sequence[int] | None = None, workers: int = 2, lookahead: int = 4
    ) -> Iterator[tuple[int, Any]]:
        """Yield ``(index, frame_or_error)`` in order, reading ahead on threads.

        Image decoding releases the GIL, so ``workers`` threads overlap reading
        with whatever the caller does with each frame. A frame that fails to
        load is yielded as its exception (an :class:`InputError`), in its
        place, so the caller decides whether to skip or stop.
        """
        from concurrent.futures import ThreadPoolExecutor

        idx = list(range(len(self))) if indices is None else [int(i) for i in indices]

        def load(i):
            try:
                return self[i]
            except Exception as e:  # handed to the caller in order
                return e

        if workers <= 1:
            for i in idx:
                yield i, load(i)
            return
        with ThreadPoolExecutor(workers) as pool:
            pending = [pool.submit(load, i) for i in idx[:lookahead]]
            for k, i in enumerate(idx):
                if k + lookahead < len(idx):
                    pending.append(pool.submit(load, idx[k + lookahead]))
                yield i, pending[k].result()
                pending[k] = None

    @property
    def cameras(self) -> list[Camera]:
        """Every frame's camera, without reading any image."""
        return [r.camera for r in self.records]

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.records]

    @property
    def has_depth(self) -> bool:
        return any(r.has_depth for r in self.records)

    def subset(self, indices: Sequence[int], skipped: list[SkippedFrame] | None = None) -> Scene:
        """A scene of some of these frames (same loader; frames renumbered).

        ``skipped`` adds to this scene's skipped frames (for example frames a
        stage dropped as blurry).
        """
        idx = [int(i) for i in indices]
        records = [self.records[i] for i in idx]
        parent = self.loader

        def loader(j: int, rec: FrameRecord) -> Frame:
            return replace(parent(idx[j], rec), index=j)

        return replace(self, records=records, loader=loader, skipped=self.skipped + list(skipped or []))

    def skipped_count(self, kind: str) -> int:
        return sum(1 for s in self.skipped if s.kind == kind)

    def camera_centers(self) -> np.ndarray:
        """(N, 3) camera centres in world coordinates."""
        return np.array([c.center for c in self.cameras]).reshape(-1, 3)
