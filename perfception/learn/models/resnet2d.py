"""2D ResNets for image classification, in torchvision's module layout.

ResNet18/34/50/101/152 (He et al.), ResNeXt50 32x4d / ResNeXt101 32x8d and
WideResNet50/101 (width x2), written here because torchvision's wheel for
the pinned torch does not load beside the CPU build. Module names follow
torchvision's (``conv1``, ``bn1``, ``layer1.0.conv1``, ...,
``layer2.0.downsample.0``, ``fc``), so a torchvision ``state_dict`` loads
with ``load_state_dict`` as it is, and parameter counts match torchvision's.

``zero_init_residual`` zeroes the last batch norm of every residual block
(each block starts as the identity: Goyal et al.'s recipe, the paper's).
Input: (B, 3, H, W) float images normalised with :data:`IMAGENET_MEAN` /
:data:`IMAGENET_STD`; output: (B, num_classes) logits.
"""

from __future__ import annotations

import torch
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock2d(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample=None, groups=1, base_width=64):
        super().__init__()
        if groups != 1 or base_width != 64:
            raise ValueError("BasicBlock2d supports only groups=1 and base_width=64")
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def last_bn(self) -> nn.BatchNorm2d:
        return self.bn2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck2d(nn.Module):
    """torchvision's v1.5 bottleneck: the stride on the 3x3 convolution."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample=None, groups=1, base_width=64):
        super().__init__()
        width = int(planes * (base_width / 64.0)) * groups
        self.conv1 = nn.Conv2d(inplanes, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, groups=groups, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def last_bn(self) -> nn.BatchNorm2d:
        return self.bn3

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


#: name -> (block, blocks per stage, groups, width per group)
CONFIGS_2D = {
    "resnet18": (BasicBlock2d, (2, 2, 2, 2), 1, 64),
    "resnet34": (BasicBlock2d, (3, 4, 6, 3), 1, 64),
    "resnet50": (Bottleneck2d, (3, 4, 6, 3), 1, 64),
    "resnet101": (Bottleneck2d, (3, 4, 23, 3), 1, 64),
    "resnet152": (Bottleneck2d, (3, 8, 36, 3), 1, 64),
    "resnext50_32x4d": (Bottleneck2d, (3, 4, 6, 3), 32, 4),
    "resnext101_32x8d": (Bottleneck2d, (3, 4, 23, 3), 32, 8),
    "wide_resnet50_2": (Bottleneck2d, (3, 4, 6, 3), 1, 128),
    "wide_resnet101_2": (Bottleneck2d, (3, 4, 23, 3), 1, 128),
}


class ResNet2d(nn.Module):
    """torchvision's ResNet: 7x7 stem, max pool, four stages, average pool, ``fc``."""

    def __init__(self, name: str, num_classes: int = 1000, zero_init_residual: bool = False):
        super().__init__()
        if name not in CONFIGS_2D:
            raise ValueError(f"unknown model {name!r}; choose one of {', '.join(CONFIGS_2D)}")
        block, layers, self.groups, self.base_width = CONFIGS_2D[name]
        self.name = name
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, 64, layers[0])
        self.layer2 = self._make_layer(block, 128, layers[1], 2)
        self.layer3 = self._make_layer(block, 256, layers[2], 2)
        self.layer4 = self._make_layer(block, 512, layers[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512 * block.expansion, num_classes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if zero_init_residual:
            for m in self.modules():
                if isinstance(m, (BasicBlock2d, Bottleneck2d)):
                    nn.init.zeros_(m.last_bn().weight)

    def _make_layer(self, block, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, downsample, self.groups, self.base_width)]
        self.inplanes = planes * block.expansion
        layers += [
            block(self.inplanes, planes, groups=self.groups, base_width=self.base_width) for _ in range(1, blocks)
        ]
        return nn.Sequential(*layers)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C) pooled features before ``fc``."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.features(x))


def resnet2d(name: str, num_classes: int = 1000, zero_init_residual: bool = False) -> ResNet2d:
    return ResNet2d(name, num_classes, zero_init_residual)
