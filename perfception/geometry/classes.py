"""Semantic class tables: NYU40 ids and the ScanNet 20-class benchmark.

ScanNet's labelled meshes carry NYU40 ids (1-40, 0 = unannotated). The
benchmark keeps 20 of them; every other id maps to :data:`IGNORE_LABEL`.
Train labels are the positions 0-19 in :data:`SCANNET20_IDS`.
"""

from __future__ import annotations

import numpy as np

#: The label that losses and metrics skip (also stored in uint8 label files).
IGNORE_LABEL = 255

NYU40_NAMES = (
    "wall",
    "floor",
    "cabinet",
    "bed",
    "chair",
    "sofa",
    "table",
    "door",
    "window",
    "bookshelf",
    "picture",
    "counter",
    "blinds",
    "desk",
    "shelves",
    "curtain",
    "dresser",
    "pillow",
    "mirror",
    "floor mat",
    "clothes",
    "ceiling",
    "books",
    "refrigerator",
    "television",
    "paper",
    "towel",
    "shower curtain",
    "box",
    "whiteboard",
    "person",
    "night stand",
    "toilet",
    "sink",
    "lamp",
    "bathtub",
    "bag",
    "otherstructure",
    "otherfurniture",
    "otherprop",
)

#: NYU40 ids of the ScanNet benchmark classes, in train-label order.
SCANNET20_IDS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
SCANNET20_NAMES = tuple(NYU40_NAMES[i - 1] for i in SCANNET20_IDS)

#: The ScanNet benchmark's colour for each class (RGB, uint8), in train-label order.
SCANNET20_PALETTE = np.array(
    [
        (174, 199, 232),
        (152, 223, 138),
        (31, 119, 180),
        (255, 187, 120),
        (188, 189, 34),
        (140, 86, 75),
        (255, 152, 150),
        (214, 39, 40),
        (197, 176, 213),
        (148, 103, 189),
        (196, 156, 148),
        (23, 190, 207),
        (247, 182, 210),
        (219, 219, 141),
        (255, 127, 14),
        (158, 218, 229),
        (44, 160, 44),
        (112, 128, 144),
        (227, 119, 194),
        (82, 84, 163),
    ],
    dtype=np.uint8,
)
#: Colour for ignored / unlabelled voxels.
IGNORE_COLOR = np.array((0, 0, 0), dtype=np.uint8)


def nyu40_id(name: str) -> int:
    """The NYU40 id of a class name (``"chair"`` -> 5)."""
    try:
        return NYU40_NAMES.index(name) + 1
    except ValueError:
        raise KeyError(f"{name!r} is not an NYU40 class") from None


def nyu40_to_scannet20(ids: np.ndarray) -> np.ndarray:
    """Map NYU40 ids to ScanNet-20 train labels 0-19, others to :data:`IGNORE_LABEL`."""
    # NYU40 ids are below 256; larger ones (any id a file may hold) are ignored, never a table index
    lut = np.full(256, IGNORE_LABEL, dtype=np.int64)
    for k, i in enumerate(SCANNET20_IDS):
        lut[i] = k
    ids = np.asarray(ids, dtype=np.int64)
    out = np.full(ids.shape, IGNORE_LABEL, dtype=np.int64)
    ok = (ids >= 0) & (ids < len(lut))
    out[ok] = lut[ids[ok]]
    return out


def palette_colors(labels: np.ndarray, palette: np.ndarray = SCANNET20_PALETTE) -> np.ndarray:
    """(N,) train labels -> (N, 3) uint8 colours; ignored labels black."""
    labels = np.asarray(labels, dtype=np.int64)
    out = np.tile(IGNORE_COLOR, (len(labels), 1))
    ok = (labels >= 0) & (labels < len(palette))
    out[ok] = palette[labels[ok]]
    return out
