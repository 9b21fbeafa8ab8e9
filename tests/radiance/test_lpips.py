"""LPIPS from local weights: the mechanism (no real weights exist here to compare values)."""

import numpy as np
import pytest
import torch

from perfception.errors import InputError
from perfception.radiance.lpips import LPIPSAlex, load_lpips


def fake_weights(path):
    torch.manual_seed(0)
    net = LPIPSAlex()
    state = {}
    for i, idx in enumerate((0, 3, 6, 8, 10)):
        state[f"features.{idx}.weight"] = net.convs[i].weight.detach()
        state[f"features.{idx}.bias"] = net.convs[i].bias.detach()
        state[f"lin{i}.model.1.weight"] = net.lins[i].weight.detach().abs()
    torch.save(state, path)


def test_lpips_is_a_distance_on_images(tmp_path):
    fake_weights(tmp_path / "w.pth")
    d = load_lpips(str(tmp_path / "w.pth"))
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(64, 64, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.2, a.shape), 0, 1).astype(np.float32)
    assert d(a, a) == pytest.approx(0.0, abs=1e-7)
    assert d(a, b) > 0 and d(a, b) == pytest.approx(d(b, a), rel=1e-5)
    c = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1).astype(np.float32)
    assert d(a, c) < d(a, b)  # less noise, closer


def test_missing_weights_are_reported(tmp_path):
    with pytest.raises(InputError, match="missing"):
        load_lpips(str(tmp_path / "none.pth"))
    torch.save({"lin0.model.1.weight": torch.zeros(1, 64, 1, 1)}, tmp_path / "heads.pth")
    with pytest.raises(InputError, match="AlexNet"):
        load_lpips(str(tmp_path / "heads.pth"))
