"""Sparse 3D networks (ResNets for classification, Res16UNets for
segmentation) and 2D ResNets in torchvision's layout."""

from .res16unet import CONFIGS as UNET_CONFIGS
from .res16unet import Res16UNet, parameter_count, res16unet
from .resnet2d import CONFIGS_2D, ResNet2d, resnet2d
from .resnet3d import CONFIGS as RESNET_CONFIGS
from .resnet3d import ResNet3d, resnet3d

__all__ = [
    "Res16UNet",
    "res16unet",
    "ResNet3d",
    "resnet3d",
    "ResNet2d",
    "resnet2d",
    "parameter_count",
    "UNET_CONFIGS",
    "RESNET_CONFIGS",
    "CONFIGS_2D",
]
