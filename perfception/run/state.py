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


#: the classes a PyTorch Lightning checkpoint may pickle that are dicts underneath
#: (``hyper_parameters``); they are read as plain dicts, never imported
LIGHTNING_DICTS = (
    "pytorch_lightning.utilities.parsing.AttributeDict",
    "lightning_fabric.utilities.data.AttributeDict",
    "lightning.fabric.utilities.data.AttributeDict",
)


def load_foreign_state(path, what: str, fix: str, dict_aliases: tuple[str, ...] = LIGHTNING_DICTS) -> dict:
    """A torch file another program wrote (a Lightning checkpoint), loaded
    with ``weights_only=True``; the classes named in ``dict_aliases`` are
    read as plain dicts (their code is never imported or run). Any other
    object is refused as :func:`load_state` refuses it."""
    path = Path(path)
    aliases = [(dict, name) for name in dict_aliases]
    with torch.serialization.safe_globals(aliases):
        return _load(path, what, fix, "cpu")


def save_foreign_state(path, state: dict) -> None:
    """Write ``state`` (tensors and plain values, no format tag) for another
    program to read with ``torch.load``, through a fresh fsynced temporary file."""
    with atomic_file(Path(path)) as f:
        torch.save(plain_state(state), f)


def load_state(path, fmt: str | tuple[str, ...], what: str, fix: str, device="cpu") -> dict:
    """The state in ``path`` whose ``format`` is ``fmt`` (or one of them).

    Every failure is an :class:`InputError` naming the file: missing,
    truncated or not a torch file, holding objects other than tensors and
    plain values (refused unrun), or of another format. ``what`` names the
    file kind (``"fit checkpoint"``), ``fix`` says what to do."""
    from .output import require_complete

    path = Path(path)
    formats = (fmt,) if isinstance(fmt, str) else tuple(fmt)
    require_complete(path, what)
    state = _load(path, what, fix, device)
    if not isinstance(state, dict) or state.get("format") not in formats:
        raise InputError(path, f"is not a perfception {what}", fix)
    return state


def _load(path: Path, what: str, fix: str, device) -> object:
    try:
        with open(path, "rb") as f:
            return torch.load(f, map_location=device, weights_only=True)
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
