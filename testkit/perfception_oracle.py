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

from perfception.geometry.conventions import look_at
from testkit.data_paths import PERFCEPTION_REFERENCE as REFERENCE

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

    from testkit.lightning_release import OneStep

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
    from .lightning_release import one_step_trainer

    folder.mkdir(parents=True, exist_ok=True)
    trainer = one_step_trainer(folder, enable_checkpointing=False)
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


#: the side (pixels) and focal length of a test release's cameras
RELEASE_VIEW = 24
RELEASE_FOCAL = 26.0
CO3D_RESO = [[128, 128, 128], [256, 256, 256]]


def similarity_from_cameras(c2w: np.ndarray):
    """The authors' ``similarity_from_cameras`` (``dataloader/data_util/co3d.py``), run from its source."""
    path = REFERENCE / "dataloader" / "data_util" / "co3d.py"
    tree = ast.parse(path.read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "similarity_from_cameras")
    ns = {"np": np}
    exec(compile(ast.fix_missing_locations(ast.Module(body=[fn], type_ignores=[])), str(path), "exec"), ns)
    return ns["similarity_from_cameras"](c2w)


def sparse_grid(svox2, r: int, seed: int = 0):
    """A svox2 grid of ``r``^3 holding a soft ball of random SH (only its voxels
    allocated) and a 16-layer background whose dim cells the authors' sparsify drops."""
    g = svox2.SparseGrid(
        reso=8, radius=1.0, center=[0.0, 0.0, 0.0], basis_dim=9, background_nlayers=16, background_reso=8, device="cpu"
    )
    gen = torch.Generator().manual_seed(seed)
    ax = (torch.arange(r) + 0.5) / r * 2 - 1
    x, y, z = torch.meshgrid(ax, ax, ax, indexing="ij")
    d = 60 * (0.45 - torch.sqrt((x - 0.1) ** 2 + y**2 + (z + 0.05) ** 2)) * r / 128
    keep = d > 0
    n = int(keep.sum())
    links = torch.full((r, r, r), -1, dtype=torch.int32)
    links[keep] = torch.arange(n, dtype=torch.int32)
    g.links = links
    g.density_data = torch.nn.Parameter(d[keep][:, None].float())
    g.sh_data = torch.nn.Parameter(torch.randn(n, 27, generator=gen) * 0.3)
    g.background_data.data[..., :3] = torch.randn(g.background_data.shape[:-1] + (3,), generator=gen) * 0.5
    # dense on one half of the MSI's cells (data row k is cell (k // 8, k % 8)), empty on the other
    lit = (torch.arange(g.background_data.shape[0]) // 8 < 8)[:, None]
    g.background_data.data[..., 3] = (torch.rand(g.background_data.shape[:-1], generator=gen) * 40 + 2) * lit
    return g


def world_cameras(n: int = 12):
    """Cameras on a ring around an object at a world point far from the origin (OpenCV c2w)."""
    center = np.array([3.0, -2.0, 1.5])
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = center + 4.0 * np.array([np.cos(a), np.sin(a), 0.35])
        out.append(look_at(eye, center, up=np.array([0.0, 0.0, 1.0])))
    return np.stack(out)


def release_folder(tmp_path, svox2, r: int, reso_idx: int):
    """A CO3D release folder as the authors' hooks write it: ``(folder, checkpoint, world cameras, extrinsics)``."""
    grid = sparse_grid(svox2, r)
    module = release_module_class()(grid, CO3D_RESO, reso_idx)
    sparsify_background(grid, sigma_thresh=1.0)
    assert (grid.background_links < 0).any() and (grid.background_links >= 0).any()
    folder = tmp_path / "plenoxel_co3d_106_12650_23736"  # a release's folder name: plenoxel_co3d_<sequence>
    ckpt = save_release(module, folder)
    tag_storages_cuda(ckpt)
    world = world_cameras()
    T, sscale = similarity_from_cameras(world)
    sscale *= 2.2  # the loader's cam_scale_factor: cameras outside the cube
    extr = T @ world
    extr[:, :3, 3] *= sscale
    f, w = RELEASE_FOCAL, RELEASE_VIEW
    K = np.tile(np.array([[f, 0, w / 2, 0], [0, f, w / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), (len(world), 1, 1))
    np.savez(
        folder / "label_info.npz",
        T=T,
        sscale=sscale,
        class_label="teddybear",
        extrinsics=extr,
        intrinsics=K,
        image_sizes=np.tile([RELEASE_VIEW, RELEASE_VIEW], (len(world), 1)),
    )
    (folder / "class_info.txt").write_text("teddybear")
    return folder, ckpt, world, extr


def restored_grid(svox2, ckpt, r: int):
    """The grid the authors' on_load_checkpoint restores from ``ckpt``, as svox2 renders it (white, no MSI)."""
    shell = svox2.SparseGrid(reso=8, basis_dim=9, background_nlayers=16, background_reso=8, device="cpu")
    module = release_module_class()(shell, CO3D_RESO, 0)
    load_release(module, ckpt)
    assert tuple(shell.links.shape) == (r, r, r)
    shell.background_nlayers = 0  # svox2: use_background is background_nlayers > 0
    return shell
