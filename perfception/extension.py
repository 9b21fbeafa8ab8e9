"""C++/OpenMP CPU kernels built with ``torch.utils.cpp_extension`` on first use.

Each kernel is compiled once (cached by torch under
``~/.cache/torch_extensions``) and every caller keeps a PyTorch path beside
it: when a kernel cannot be built (no compiler, no ninja) one warning says
why and the PyTorch path runs instead. Set ``PERFCEPTION_NO_KERNEL=1`` to
never try (every stage then uses its PyTorch path).
"""

from __future__ import annotations

import hashlib
import importlib
import os
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, ClassVar

#: How a fused op may run: ``auto`` (the kernel where it can), ``kernel``, ``torch``.
BACKENDS = ("auto", "kernel", "torch")
#: A build lock older than this (seconds) is a killed build's, not a live one.
STALE_LOCK_S = 600.0

#: the C++ files of every kernel built in this process (what a benchmark record hashes, :mod:`._code_log`)
LOADED_SOURCES: set = set()

FLAGS = ["-O3", "-fopenmp", "-march=native", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math"]


@dataclass
class CppKernel:
    """One lazily built extension: ``name``, its ``source`` file, ``what`` it
    is (for the warning) and the ``headers`` it includes (their contents join
    the build flags, so that editing one rebuilds).

    The build lives under :attr:`build_name`, ``name`` plus a digest of the
    source's location and the torch it builds against: ninja rebuilds when
    the compile command changes, and two checkouts (or two virtual
    environments) sharing torch's cache under one name would rebuild each
    other's kernel on every switch.
    """

    name: str
    source: Path
    what: str
    headers: tuple = ()
    _module: Any = field(default=None, init=False, repr=False)
    _failed: str | None = field(default=None, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def load(self, verbose: bool = False):
        """The compiled module, or None (with one warning) if it cannot be built."""
        if self._module is not None or self._failed is not None:
            return self._module
        with self._lock:
            if self._module is not None or self._failed is not None:
                return self._module
            if os.environ.get("PERFCEPTION_NO_KERNEL"):
                self._failed = "disabled by PERFCEPTION_NO_KERNEL"
                return None
            try:
                from torch.utils.cpp_extension import load

                self._clear_stale_lock()

                self._module = load(
                    name=self.build_name,
                    sources=[str(self.source)],
                    extra_cflags=FLAGS + self._header_flag(),
                    extra_ldflags=["-fopenmp"],
                    verbose=verbose,
                )
                LOADED_SOURCES.update(str(p) for p in (self.source, *self.headers))
            except Exception as e:  # a missing compiler, headers or ninja
                msg = str(e).strip()
                self._failed = f"{type(e).__name__}: {msg.splitlines()[-1] if msg else ''}"
                warnings.warn(
                    f"the {self.what} could not be built ({self._failed}); using the slower PyTorch path. "
                    "Install a C++ compiler (g++) and ninja to enable it.",
                    RuntimeWarning,
                    stacklevel=3,
                )
        return self._module

    def _clear_stale_lock(self, max_age_s: float = STALE_LOCK_S) -> None:
        """A build killed part way leaves torch's ``lock`` file in the build
        folder, and every later build then waits on it forever: remove one
        older than ``max_age_s`` (a live build refreshes nothing, but none
        takes minutes here), with a warning."""
        from torch.utils.cpp_extension import get_default_build_root

        lock = Path(os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root()) / self.build_name / "lock"
        try:
            age = time.time() - lock.stat().st_mtime
        except FileNotFoundError:
            return
        if age > max_age_s:
            warnings.warn(
                f"removing a stale build lock {lock} ({age:.0f} s old: a build of the {self.what} was killed)",
                RuntimeWarning,
                stacklevel=4,
            )
            lock.unlink(missing_ok=True)

    @property
    def build_name(self) -> str:
        """The name torch builds and caches the module under (see the class docstring)."""
        import torch

        where = f"{Path(self.source).resolve()}|{Path(torch.__file__).resolve().parent}|{torch.__version__}"
        return f"{self.name}_{hashlib.sha1(where.encode()).hexdigest()[:10]}"

    def _header_flag(self) -> list:
        if not self.headers:
            return []
        digest = hashlib.sha1(b"".join(Path(h).read_bytes() for h in sorted(map(str, self.headers)))).hexdigest()[:16]
        return [f"-DPERFCEPTION_HEADERS_{digest}"]

    def for_backend(self, backend: str, device="cpu", usable: bool = True, needs: str = "CPU tensors"):
        """The one backend rule, for every fused op: the module to run under
        ``backend`` for tensors on ``device``, or None for the PyTorch path.

        ``"torch"``: None (the kernel is never built or called); ``"kernel"``:
        the module, or an error saying why it cannot run (tensors not on the
        CPU, or not ``usable``, say of a dtype it lacks; no build);
        ``"auto"``: the module for usable CPU tensors when it builds, else None."""
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
        if backend == "torch":
            return None
        import torch

        on_cpu = torch.device(device).type == "cpu"
        if backend == "auto":
            return self.load() if on_cpu and usable else None
        if not (on_cpu and usable):
            raise ValueError(f"the {self.what} takes {needs}, not these (on {device})")
        mod = self.load()
        if mod is None:
            raise RuntimeError(f"the {self.what} is unavailable: {self.status()}")
        return mod

    def status(self) -> str:
        """'ready', 'not built yet' or why it is unavailable."""
        if self._module is not None:
            return "ready"
        return self._failed or "not built yet"


class Backend(str):
    """A resolved backend, ``"kernel"`` or ``"torch"`` (a ``str``, so it is
    recorded and compared as its name), and the module of its ops.

    A package with a compiled kernel has a backend seam: two modules with
    the same functions (``_kernel``, every compiled call; ``_torch_impl``,
    the PyTorch path) and a subclass of this naming them in
    ``IMPLEMENTATIONS``. A run resolves its backend once (the package's
    ``Backend.of``) and passes it down; a resolved one passes through."""

    #: the seam's module for each resolved name (set by each package's subclass)
    IMPLEMENTATIONS: ClassVar[dict[str, str]] = {}

    @classmethod
    def resolve(cls, kernel: CppKernel, backend: str, device="cpu", usable: bool = True, needs: str = "CPU tensors"):
        """``backend`` (a name, or one already resolved: returned as it is) for
        tensors on ``device``, by :meth:`CppKernel.for_backend`'s rule."""
        if isinstance(backend, cls):
            return backend
        return cls("torch" if kernel.for_backend(backend, device, usable, needs) is None else "kernel")

    @property
    def ops(self) -> ModuleType:
        """The seam module of this backend (the same functions on both)."""
        return importlib.import_module(self.IMPLEMENTATIONS[str(self)])
