"""Voxels of an R^3 grid as linear indices and back: ``(x * R + y) * R + z``
(row-major, x slowest), the order every grid of the package keeps its voxels
in and the scene file stores them in. Works on numpy arrays and on torch
tensors alike (the result is of the input's kind, int64).

>>> import numpy as np
>>> linear_index(np.array([[1, 2, 3]]), 4)
array([27])
>>> grid_coords(np.array([27]), 4)
array([[1, 2, 3]])
"""

from __future__ import annotations

import numpy as np


def linear_index(coords, r: int):
    """(N, 3) integer voxel coordinates -> (N,) int64 linear indices."""
    c = coords.long() if hasattr(coords, "long") else coords.astype("int64")
    return (c[:, 0] * r + c[:, 1]) * r + c[:, 2]


def grid_coords(index, r: int):
    """(N,) linear indices -> (N, 3) int64 voxel coordinates."""
    i = index.long() if hasattr(index, "long") else np.asarray(index).astype(np.int64)
    out = i.new_empty((len(i), 3)) if hasattr(i, "new_empty") else np.empty((len(i), 3), np.int64)
    out[:, 0] = i // (r * r)
    out[:, 1] = (i // r) % r
    out[:, 2] = i % r
    return out
