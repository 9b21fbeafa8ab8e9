"""PeRFception's own release hooks, run as the oracle of the release format.

``../shared/reference/perfception-a3c34d4`` is the authors' code at the
commit that wrote the releases (Apache-2.0). Its ``LitPlenoxel`` methods
``on_save_checkpoint``, ``on_load_checkpoint``, ``quantize_data`` and
``dequantize_data``, and its grid's ``sparsify_background``, are read from
their source with :mod:`ast` and compiled into a CPU Lightning module whose
``model`` is svox2's ``SparseGrid`` (``../shared/reference/svox2-ee80e2c``);
nothing of it is copied here. What they need from a GPU build stands in on
the CPU: ``torch.cuda.ByteTensor`` / ``HalfTensor`` are the CPU types (the
storages a release holds are tagged ``cuda:0`` afterwards, by
:func:`tag_storages_cuda`), and ``_C.dilate`` is a 3x3 max filter. The
module's attributes are ``LitPlenoxel.__init__``'s defaults, read from its
signature, with the release configs' ``quantize = True``.
"""

from __future__ import annotations

import ast
import io
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.data_paths import PERFCEPTION_REFERENCE as REFERENCE

MODEL = REFERENCE / "model" / "plenoxel_torch" / "model.py"
GRID = REFERENCE / "model" / "plenoxel_torch" / "sparse_grid.py"
HOOKS = ("on_save_checkpoint", "on_load_checkpoint", "quantize_data", "dequantize_data")

pl = pytest.importorskip("pytorch_lightning")


class _CpuCuda:
    """``torch.cuda``'s tensor types as the CPU's (the hooks cast with them)."""

    ByteTensor = torch.ByteTensor
    HalfTensor = torch.HalfTensor
    FloatTensor = torch.FloatTensor


class _Torch(types.ModuleType):
    """``torch`` with :class:`_CpuCuda` for ``torch.cuda``."""

    cuda = _CpuCuda

    def __getattr__(self, name):
        return getattr(torch, name)


def _dilate(mask: torch.Tensor) -> torch.Tensor:
    """``_C.dilate`` on the CPU: a cell is set when it or one of its 3x3 neighbours (per layer) is."""
    m = mask.permute(2, 0, 1).float()[:, None]  # (L, 1, W, H)
    out = torch.nn.functional.max_pool2d(m, 3, stride=1, padding=1)
    return out[:, 0].permute(1, 2, 0) > 0


def _source_class(path: Path, name: str) -> ast.ClassDef:
    if not path.is_file():
        pytest.skip(f"PeRFception's reference code is not at {REFERENCE}")
    tree = ast.parse(path.read_text())
    return next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == name)


def _compiled(path: Path, cls_name: str, methods: tuple, base: str, namespace: dict):
    """A class ``cls_name`` with ``methods`` of the reference class (their source, compiled), on ``base``."""
    src = _source_class(path, cls_name)
    body = [n for n in src.body if isinstance(n, ast.FunctionDef) and n.name in methods]
    assert {f.name for f in body} == set(methods), f"the reference {cls_name} lacks some of {methods}"
    cls = ast.ClassDef(
        name=f"Reference{cls_name}", bases=[ast.Name(base, ast.Load())], keywords=[], body=body, decorator_list=[]
    )
    module = ast.fix_missing_locations(ast.Module(body=[cls], type_ignores=[]))
    exec(compile(module, str(path), "exec"), namespace)
    return namespace[f"Reference{cls_name}"]


def init_defaults() -> dict:
    """``LitPlenoxel.__init__``'s keyword defaults (literals), read from its source."""
    init = next(
        n for n in _source_class(MODEL, "LitPlenoxel").body if isinstance(n, ast.FunctionDef) and n.name == "__init__"
    )
    args = init.args.args[-len(init.args.defaults) :]
    out = {}
    for a, d in zip(args, init.args.defaults):
        try:
            out[a.arg] = ast.literal_eval(d)
        except ValueError:
            pass
    return out


def release_module_class():
    """A Lightning module class with the authors' four checkpoint hooks."""
    namespace = {"torch": _Torch("torch"), "nn": torch.nn, "np": np, "LightningModule": pl.LightningModule}
    hooks = _compiled(MODEL, "LitPlenoxel", HOOKS, "LightningModule", namespace)
    defaults = init_defaults()

    from tests.radiance.lightning_release import OneStep

    class ReleaseModule(OneStep, hooks):
        def __init__(self, grid, reso_list, reso_idx: int, quantize: bool = True):
            super().__init__()
            for k, v in defaults.items():  # as LitPlenoxel.__init__ keeps them (the hooks read a few)
                if not hasattr(self, k):
                    setattr(self, k, v)
            self.quantize = quantize
            self.model = grid
            self.reso_list = reso_list
            self.reso_idx = reso_idx
            self.automatic_optimization = False

    return ReleaseModule


def sparsify_background(grid, sigma_thresh: float = 1.0, dilate: int = 1) -> None:
    """The authors' ``SparseGrid.sparsify_background`` on a svox2 grid (as ``ResampleCallBack`` calls it)."""
    namespace = {"torch": torch, "nn": torch.nn, "_C": types.SimpleNamespace(dilate=_dilate), "object": object}
    cls = _compiled(GRID, "SparseGrid", ("sparsify_background",), "object", namespace)
    cls.sparsify_background(grid, sigma_thresh, dilate)


def save_release(module, folder: Path, name: str = "last.ckpt") -> Path:
    """``Trainer.save_checkpoint`` of ``module`` after one step (the hooks run inside it)."""
    folder.mkdir(parents=True, exist_ok=True)
    trainer = pl.Trainer(
        max_epochs=1,
        limit_train_batches=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=str(folder),
        accelerator="cpu",
        enable_checkpointing=False,
    )
    trainer.fit(module)
    trainer.save_checkpoint(str(folder / name))
    return folder / name


def load_release(module, path: Path) -> dict:
    """The authors' ``on_load_checkpoint`` on ``module`` (its grid restored from ``path``)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    module.on_load_checkpoint(ckpt)
    return ckpt


def tag_storages_cuda(path: Path) -> None:
    """Rewrite a torch file so that every storage says it lives on ``cuda:0``
    (as the releases' GPU-quantised tensors do): the location strings of
    its pickle, nothing else."""
    with zipfile.ZipFile(path) as z:
        members = [(i, z.read(i)) for i in z.infolist()]
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for info, data in members:
            if info.filename.endswith("data.pkl"):
                data = data.replace(b"X\x03\x00\x00\x00cpu", b"X\x06\x00\x00\x00cuda:0")
                assert b"cuda:0" in data
            z.writestr(info, data)
    path.write_bytes(out.getvalue())
