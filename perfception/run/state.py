"""State files (checkpoints, trained models): tensors and plain values only.

A state is a dict of tensors, numbers, strings, booleans, ``None`` and
lists, tuples and dicts of those; it carries a ``format`` tag. It is written
with :func:`torch.save` through :func:`perfception.io.atomic_file` (a fresh
temporary file, fsynced, renamed) and read with ``weights_only=True``, whose
unpickler refuses every object that is not one of those: a file that would
run code when unpickled is refused before any of it runs.
This module is the only place that calls ``torch.save`` and ``torch.load``.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..io import atomic_file

_PLAIN = (str, int, float, bool, type(None))


def plain_state(value, where: str = "state"):
    """``value`` with numpy arrays and scalars turned into tensors and Python
    numbers; a ``TypeError`` names anything else (a programming error: a state
    must load under ``weights_only``)."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, _PLAIN):
        return value
    if isinstance(value, dict):
        return {k: plain_state(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        out = [plain_state(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return out if isinstance(value, list) else tuple(out)
    raise TypeError(f"{where} is a {type(value).__name__}: a state holds tensors and plain values only")


def save_state(path, state: dict, fmt: str) -> None:
    """Write ``state`` (see the module docstring) tagged ``format = fmt``."""
    state = plain_state({**state, "format": fmt})
    with atomic_file(Path(path)) as f:
        torch.save(state, f)


def load_state(path, fmt: str | tuple[str, ...], what: str, fix: str, device="cpu") -> dict:
    """The state in ``path`` whose ``format`` is ``fmt`` (or one of them).

    Every failure is an :class:`InputError` naming the file: missing,
    truncated or not a torch file, holding objects other than tensors and
    plain values (refused unrun), or of another format. ``what`` names the
    file kind (``"fit checkpoint"``), ``fix`` says what to do."""
    path = Path(path)
    formats = (fmt,) if isinstance(fmt, str) else tuple(fmt)
    try:
        with open(path, "rb") as f:
            state = torch.load(f, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise InputError(path, f"the {what} is missing", fix) from None
    except pickle.UnpicklingError as e:
        if "Weights only load failed" in str(e):
            raise InputError(
                path,
                f"holds pickled objects other than tensors and plain values, which could run code when loaded; "
                f"it was not loaded (a {what} holds none)",
                f"use a {what} written by perfception; {fix}",
            ) from None
        raise InputError(path, f"cannot be read as a {what} (UnpicklingError)", fix) from None
    except Exception as e:  # zip/pickle errors of a truncated or foreign file
        raise InputError(path, f"cannot be read as a {what} ({type(e).__name__})", fix) from None
    if not isinstance(state, dict) or state.get("format") not in formats:
        raise InputError(path, f"is not a perfception {what}", fix)
    return state
