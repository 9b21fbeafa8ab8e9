"""Shape checks at the public tensor functions, with errors that name the
function, the argument, the shape it has and the shape it needs.

Works on anything with ``.shape`` (torch tensors, numpy arrays), so every
subpackage may use it.

>>> import numpy as np
>>> check_shape("f", "points", np.zeros((4, 3)), ("N", 3))
{'N': 4}
>>> check_shape("f", "colors", np.zeros((5, 3)), ("N", 3), {"N": 4})
Traceback (most recent call last):
...
perfception.shapes.ShapeError: f: colors has shape (5, 3), expected (N, 3) with N = 4
"""

from __future__ import annotations


class ShapeError(ValueError):
    """An argument of the wrong shape (a programming error, not bad input)."""


def check_shape(where: str, name: str, value, expected: tuple, sizes: dict | None = None) -> dict:
    """Check ``value.shape`` against ``expected``: ints must match, ``None``
    matches anything, a string is a size bound on first use and equal at every
    later one (``sizes`` carries bindings between calls). Returns the bindings.

    Raises:
        ShapeError: naming ``where``, the argument and both shapes.
    """
    sizes = dict(sizes or {})
    shape = tuple(int(s) for s in getattr(value, "shape", ()))
    ok = len(shape) == len(expected)
    if ok:
        for dim, want in zip(shape, expected):
            if want is None:
                continue
            if isinstance(want, str):
                if sizes.setdefault(want, dim) != dim:
                    ok = False
            elif dim != want:
                ok = False
    if not ok:
        shown = (
            "(" + ", ".join("*" if w is None else str(w) for w in expected) + ("," if len(expected) == 1 else "") + ")"
        )
        bound = [f"{k} = {v}" for k, v in sizes.items() if k in expected and isinstance(k, str)]
        with_ = f" with {', '.join(bound)}" if bound else ""
        raise ShapeError(f"{where}: {name} has shape {shape}, expected {shown}{with_}")
    return sizes
