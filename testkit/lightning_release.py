"""A genuine PyTorch Lightning checkpoint in the PeRFception releases'
layout, written by Lightning itself (its own top-level keys,
``hyper_parameters``, versions, callback states) around a state dict laid
out as the authors' ``LitPlenoxel.on_save_checkpoint`` lays it out. The
layout is written here from the format's description (see
``perfception/radiance/formats/perfception_release.py``), not from their code."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pl = pytest.importorskip("pytorch_lightning")


def quantize(x: torch.Tensor):
    lo = x.min(dim=0, keepdim=True)[0]
    scale = (x.max(dim=0, keepdim=True)[0] - lo) / 255.0
    return torch.round((x - lo) / (scale + 1e-12)).clamp(0, 255).to(torch.uint8), lo, scale


class Grid(torch.nn.Module):
    def __init__(self, r: int, n: int, nlayers: int, bg_reso: int):
        super().__init__()
        g = torch.Generator().manual_seed(3)
        flat = torch.randperm(r**3, generator=g)[:n]
        links = torch.full((r**3,), -1, dtype=torch.int32)
        links[flat] = torch.arange(n, dtype=torch.int32)
        self.register_buffer("links", links.reshape(r, r, r))
        self.density_data = torch.nn.Parameter(torch.rand(n, 1, generator=g) * 30)
        self.sh_data = torch.nn.Parameter(torch.randn(n, 27, generator=g) * 0.4)
        self.basis_data = torch.nn.Parameter(torch.empty(0, 0, 0, 0), requires_grad=False)
        if nlayers:
            self.register_buffer(
                "background_links", torch.arange(2 * bg_reso**2, dtype=torch.int32).reshape(2 * bg_reso, bg_reso)
            )
            self.background_data = torch.nn.Parameter(torch.rand(2 * bg_reso**2, nlayers, 4, generator=g))
        else:
            self.background_data = torch.nn.Parameter(torch.empty(0, 0, 0), requires_grad=False)


class OneStep:
    """What a Lightning module needs to be fitted for one step that changes
    nothing (so that ``Trainer.save_checkpoint`` has a trained module to save)."""

    def training_step(self, batch, batch_idx):
        return None

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.zeros(1, 1))

    def configure_optimizers(self):
        return None


class LitPlenoxel(OneStep, pl.LightningModule):
    """The releases' module, as far as its checkpoint shows it."""

    def __init__(
        self,
        reso: str = "[[8, 8, 8], [16, 16, 16]]",
        reso_idx: int = 1,
        n: int = 300,
        quantize: bool = True,
        background_nlayers: int = 0,
        background_reso: int = 4,
    ):
        super().__init__()
        self.save_hyperparameters()  # -> hyper_parameters, an AttributeDict, as the releases hold
        self.automatic_optimization = False
        self.reso_list = eval(reso)
        self.reso_idx = reso_idx
        self.quantize = quantize
        self.model = Grid(self.reso_list[reso_idx][0], n, background_nlayers, background_reso)

    def on_save_checkpoint(self, checkpoint) -> None:
        sd = checkpoint["state_dict"]
        checkpoint["reso_idx"] = self.reso_idx
        links = sd.pop("model.links")
        r = self.reso_list[self.reso_idx]
        where = torch.stack(torch.where(links >= 0))
        where = where[:, links[links >= 0].argsort()]  # data row order
        sd["model.links_idx"] = r[1] * r[2] * where[0] + r[2] * where[1] + where[2]
        sh = sd.pop("model.sh_data")
        if self.quantize:
            sh, checkpoint["model.sh_data_min"], checkpoint["model.sh_data_scale"] = quantize(sh)
        sd["model.sh_data"] = sh
        bg = sd.pop("model.background_data")
        if self.hparams.background_nlayers and self.quantize:
            bg, checkpoint["model.background_data_min"], checkpoint["model.background_data_scale"] = quantize(bg)
        sd["model.background_data"] = bg
        sd["model.density_data"] = sd.pop("model.density_data")


def one_step_trainer(folder: Path, **kw):
    """A CPU Lightning ``Trainer`` that runs one training step, quietly, in ``folder``."""
    quiet = {"logger": False, "enable_progress_bar": False, "enable_model_summary": False}
    return pl.Trainer(
        max_epochs=1, limit_train_batches=1, default_root_dir=str(folder), accelerator="cpu", **quiet, **kw
    )


def write_release(folder: Path, name: str = "last.ckpt", config: str | None = "gin", **kw) -> LitPlenoxel:
    """Fit nothing for one step and save the checkpoint as the releases do."""
    module = LitPlenoxel(**kw)
    trainer = one_step_trainer(folder, callbacks=[pl.callbacks.ModelCheckpoint(dirpath=str(folder), save_last=False)])
    trainer.fit(module)
    folder.mkdir(parents=True, exist_ok=True)
    trainer.save_checkpoint(str(folder / name))
    # Lightning 1.5 (the releases') pickled hyper_parameters as its AttributeDict;
    # 2.x writes a dict: put the class back so the loader meets what the releases hold
    from pytorch_lightning.utilities.parsing import AttributeDict

    ckpt = torch.load(folder / name, weights_only=False)
    ckpt["hyper_parameters"] = AttributeDict(ckpt["hyper_parameters"])
    ckpt["pytorch-lightning_version"] = "1.5.5"
    torch.save(ckpt, folder / name)
    if config == "gin":
        (folder / "config.gin").write_text(
            f"LitPlenoxel.reso = {module.hparams.reso}\nLitPlenoxel.background_nlayers = "
            f"{module.hparams.background_nlayers}\n"
        )
    elif config == "args":
        (folder / "args.txt").write_text(f"basedir = ./logs\nreso = {module.hparams.reso}\nseed = 0\n")
    return module


def voxels_of(module: LitPlenoxel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The module's (coords (N, 3), density (N,), SH (N, 27)) in row-major voxel order."""
    g = module.model
    links = g.links.reshape(-1)
    flat = torch.nonzero(links >= 0)[:, 0]
    rows = links[flat].long()
    r = g.links.shape[0]
    flat = flat.numpy()
    coords = np.stack([flat // (r * r), flat // r % r, flat % r], 1)
    return coords, g.density_data.detach()[rows, 0].numpy(), g.sh_data.detach()[rows].numpy()
