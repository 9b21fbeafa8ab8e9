"""LPIPS (Zhang et al. 2018, v0.1, AlexNet variant) from local weight files.

No weights ship with perfception and none can be downloaded here, so LPIPS
is computed only when the user points to them:

* the AlexNet backbone as torchvision stores it (keys ``features.0.weight``
  ... ``features.10.bias``, e.g. ``alexnet-owt-7be5be79.pth``), and
* the LPIPS linear heads as the ``lpips`` package stores them (keys
  ``lin0.model.1.weight`` ... ``lin4.model.1.weight``, its ``alex.pth``),

either as one file holding both or as ``BACKBONE,HEADS``. The network is
defined here (no torchvision needed): inputs scaled to [-1, 1], LPIPS's
scaling layer, features after the five ReLUs, unit-normalised over
channels, squared differences weighted by the heads, averaged over space
and summed over layers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import InputError

_CONVS = (
    (0, 3, 64, 11, 4, 2),
    (3, 64, 192, 5, 1, 2),
    (6, 192, 384, 3, 1, 1),
    (8, 384, 256, 3, 1, 1),
    (10, 256, 256, 3, 1, 1),
)
_CHANNELS = (64, 192, 384, 256, 256)


class LPIPSAlex(nn.Module):
    def __init__(self):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(ci, co, k, s, p) for _, ci, co, k, s, p in _CONVS])
        self.lins = nn.ModuleList([nn.Conv2d(c, 1, 1, bias=False) for c in _CHANNELS])
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))

    def features(self, x: torch.Tensor) -> list:
        x = (x - self.shift) / self.scale
        feats = []
        for i, conv in enumerate(self.convs):
            if i in (1, 2):
                x = nn.functional.max_pool2d(x, 3, 2)
            x = torch.relu(conv(x))
            feats.append(x)
        return feats

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """a, b: (B, 3, H, W) in [-1, 1] -> (B,) distances."""
        total = 0
        for fa, fb, lin in zip(self.features(a), self.features(b), self.lins):
            na = fa / (fa.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            nb = fb / (fb.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + lin((na - nb) ** 2).mean(dim=(2, 3))[:, 0]
        return total


def _load_state(path: Path) -> dict:
    if not path.is_file():
        raise InputError(
            path, "the LPIPS weight file is missing", "point --lpips-weights at local AlexNet and LPIPS head weights"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(
            path,
            f"cannot be read as a PyTorch state dict ({type(e).__name__})",
            "pass torchvision's alexnet weights and lpips' alex.pth",
        ) from None


def load_lpips(spec: str):
    """A function ``(pred (H, W, 3), gt (H, W, 3)) -> float`` from local weights (see the module docstring)."""
    paths = [Path(p) for p in str(spec).split(",")]
    state = {}
    for p in paths:
        state.update(_load_state(p))
    net = LPIPSAlex()
    mapped = {}
    for i, (idx, *_rest) in enumerate(_CONVS):
        for kind in ("weight", "bias"):
            key = next((k for k in (f"features.{idx}.{kind}", f"net.slice{i + 1}.{idx}.{kind}") if k in state), None)
            if key is None:
                raise InputError(
                    paths[0],
                    f"no AlexNet weights for layer features.{idx}",
                    "include torchvision's alexnet state dict (keys features.N.weight)",
                )
            mapped[f"convs.{i}.{kind}"] = state[key]
    for i in range(5):
        key = next((k for k in (f"lin{i}.model.1.weight", f"lin{i}.weight") if k in state), None)
        if key is None:
            raise InputError(paths[-1], f"no LPIPS head lin{i}", "include lpips' alex.pth (keys linN.model.1.weight)")
        mapped[f"lins.{i}.weight"] = state[key]
    net.load_state_dict({**net.state_dict(), **mapped})
    net.eval()

    def distance(pred: np.ndarray, gt: np.ndarray) -> float:
        to = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).permute(2, 0, 1)[None] * 2 - 1
        with torch.no_grad():
            return float(net(to(np.clip(pred, 0, 1)), to(gt))[0])

    return distance
