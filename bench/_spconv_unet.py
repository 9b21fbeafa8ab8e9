"""Res16UNet34C written with spconv layers, layer for layer like
perfception.learn.models.Res16UNet (for the benchmark only)."""

from __future__ import annotations

import spconv.pytorch as spconv
import torch
from torch import nn

LAYERS = (2, 3, 4, 6, 2, 2, 2, 2)
PLANES = (32, 64, 128, 256, 256, 128, 96, 96)


class Block(nn.Module):
    def __init__(self, c_in, planes, key):
        super().__init__()
        self.conv1 = spconv.SubMConv3d(c_in, planes, 3, bias=False, indice_key=key)
        self.bn1 = nn.BatchNorm1d(planes)
        self.conv2 = spconv.SubMConv3d(planes, planes, 3, bias=False, indice_key=key)
        self.bn2 = nn.BatchNorm1d(planes)
        self.down = nn.Linear(c_in, planes, bias=False) if c_in != planes else None
        self.bn_down = nn.BatchNorm1d(planes) if c_in != planes else None

    def forward(self, x):
        out = self.conv1(x)
        out = out.replace_feature(torch.relu(self.bn1(out.features)))
        out = self.conv2(out)
        res = x.features if self.down is None else self.bn_down(self.down(x.features))
        return out.replace_feature(torch.relu(self.bn2(out.features) + res))


def layer(c_in, planes, n, key):
    blocks = []
    for _ in range(n):
        blocks.append(Block(c_in, planes, key))
        c_in = planes
    return nn.Sequential(*blocks), c_in


class SpconvRes16UNet34C(nn.Module):
    def __init__(self, c_in, n_classes):
        super().__init__()
        self.conv0 = spconv.SubMConv3d(c_in, 32, 3, bias=False, indice_key="s1")
        self.bn0 = nn.BatchNorm1d(32)
        c, skips = 32, [32]
        self.downs, self.dbns, self.encs = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i in range(4):
            self.downs.append(spconv.SparseConv3d(c, c, 2, stride=2, bias=False, indice_key=f"d{i}"))
            self.dbns.append(nn.BatchNorm1d(c))
            l, c = layer(c, PLANES[i], LAYERS[i], f"s{2 ** (i + 1)}")
            self.encs.append(l)
            skips.append(c)
        self.ups, self.ubns, self.decs = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for j, i in enumerate(range(4, 8)):
            self.ups.append(spconv.SparseInverseConv3d(c, PLANES[i], 2, indice_key=f"d{3 - j}", bias=False))
            self.ubns.append(nn.BatchNorm1d(PLANES[i]))
            l, c = layer(PLANES[i] + skips[3 - j], PLANES[i], LAYERS[i], f"s{2 ** (3 - j)}")
            self.decs.append(l)
        self.final = nn.Linear(c, n_classes)

    def forward(self, x):
        out = self.conv0(x)
        out = out.replace_feature(torch.relu(self.bn0(out.features)))
        feats = [out]
        for d, bn, enc in zip(self.downs, self.dbns, self.encs):
            out = d(out)
            out = enc(out.replace_feature(torch.relu(bn(out.features))))
            feats.append(out)
        for j, (u, bn, dec) in enumerate(zip(self.ups, self.ubns, self.decs)):
            out = u(out)
            out = out.replace_feature(torch.cat([torch.relu(bn(out.features)), feats[3 - j].features], 1))
            out = dec(out)
        return out.replace_feature(self.final(out.features))
