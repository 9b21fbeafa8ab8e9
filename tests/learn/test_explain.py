"""GradCAM++ on a classifier whose answer is known: it can only see one square."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from perfception.learn.classification.explain import default_layer, gradcam_plus_plus, overlay
from perfception.learn.models.resnet2d import resnet2d

SIZE, SQUARE = 32, 8


def _images(n: int, rng: np.random.Generator, classes: int = 3):
    """Grey noise with one 8x8 square at a random place: red is class 0,
    blue class 1; class 2 has no square (so each colour is evidence the
    network must find, not the absence of the other)."""
    x = rng.uniform(0.3, 0.7, (n, 1, SIZE, SIZE)).astype(np.float32).repeat(3, 1)  # grey: colour only in the square
    y = rng.integers(0, classes, n)
    boxes = rng.integers(0, SIZE - SQUARE, (n, 2))
    for i, (r, c) in enumerate(boxes):
        if y[i] < 2:
            x[i, :, r : r + SQUARE, c : c + SQUARE] = 0.0
            x[i, 0 if y[i] == 0 else 2, r : r + SQUARE, c : c + SQUARE] = 1.0
    return torch.from_numpy(x), torch.from_numpy(y), boxes


class SmallNet(nn.Module):
    """Two 3x3 convolutions, global average pooling, a linear head."""

    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 16, 3, padding=1))
        self.act = nn.ReLU()
        self.fc = nn.Linear(16, 3)

    def forward(self, x):
        return self.fc(self.act(self.features(x)).mean((2, 3)))


def test_the_heat_lies_on_the_only_region_the_classifier_can_use():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = SmallNet()
    opt = torch.optim.Adam(net.parameters(), 1e-2)
    for _ in range(200):
        x, y, _ = _images(32, rng)
        opt.zero_grad()
        nn.functional.cross_entropy(net(x), y).backward()
        opt.step()
    x, y, boxes = _images(16, np.random.default_rng(1), classes=2)  # a square in each
    maps = gradcam_plus_plus(net, x, net.act)
    assert [m.class_index for m in maps] == y.tolist()  # it learned the task
    share = []
    for m, (r, c) in zip(maps, boxes):
        assert m.heat.shape == (SIZE, SIZE) and m.heat.min() >= 0 and m.heat.max() == np.float32(1.0)
        inside = m.heat[max(r - 1, 0) : r + SQUARE + 1, max(c - 1, 0) : c + SQUARE + 1].sum()
        share.append(inside / m.heat.sum())
    # the square (and its one-pixel rim, the convolutions' reach) is 10 % of the image
    assert min(share) > 0.6, share
    # the other class's map is a different picture: the class picks the weights
    other = gradcam_plus_plus(net, x[:1], net.act, classes=[1 - int(y[0])])[0]
    assert other.class_index == 1 - int(y[0]) and other.probability < 0.5
    assert not np.allclose(other.heat, maps[0].heat, atol=0.05)


def test_a_resnet_is_explained_at_its_last_stage_and_the_overlay_is_an_image():
    net = resnet2d("resnet18", num_classes=3)
    x = torch.rand(2, 3, 64, 64)
    maps = gradcam_plus_plus(net, x, default_layer(net))
    assert len(maps) == 2 and maps[0].heat.shape == (64, 64) and 0 <= maps[0].probability <= 1
    img = overlay(np.full((64, 64, 3), 0.5, np.float32), maps[0].heat)
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
