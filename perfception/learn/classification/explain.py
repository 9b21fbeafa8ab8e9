"""Class-activation maps of the 2D classifiers: GradCAM++ (Chattopadhyay et
al., 2018), as the paper's figures show them.

For a target layer with activations ``A`` (K, h, w) and the class score
``S`` (the logit), GradCAM++ weighs each channel by the positive gradients
of ``exp(S)``, each position's share given by the closed form of the paper's
Eq. 19 (with ``exp`` the higher derivatives are powers of the first):

    g = dS/dA,  alpha_kij = g^2 / (2 g^2 + sum_ab A_kab g^3)   (0 where g = 0)
    w_k = sum_ij alpha_kij relu(g_kij)
    L_ij = relu(sum_k w_k A_kij)

``L`` is brought to the image's size bilinearly and scaled to [0, 1]. Any
module with a target submodule works (tests use a small CNN);
:func:`default_layer` picks a torchvision-layout ResNet's ``layer4``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

#: below this the denominator of alpha is treated as zero
EPS = 1e-12


@dataclass(frozen=True)
class ActivationMap:
    """One image's map: ``heat`` (H, W) float32 in [0, 1] at the image's
    size, for class ``class_index`` (the predicted one unless asked),
    whose probability is ``probability``."""

    heat: np.ndarray
    class_index: int
    probability: float


def default_layer(model: torch.nn.Module) -> torch.nn.Module:
    """The last convolutional stage of a ResNet (``layer4``), the layer GradCAM++ explains."""
    layer = getattr(model, "layer4", None)
    if layer is None:
        raise ValueError(f"{type(model).__name__} has no layer4: pass the layer to explain")
    return layer


def gradcam_plus_plus(
    model: torch.nn.Module, images: torch.Tensor, layer: torch.nn.Module, classes: list[int] | None = None
) -> list[ActivationMap]:
    """GradCAM++ maps of ``images`` (B, 3, H, W), as the network takes them,
    at ``layer`` (see the module docstring), for ``classes`` (one per image;
    default: each image's predicted class). The model is run in eval mode."""
    model.eval()
    saved: dict = {}

    def keep(_module, _inputs, output):
        output.retain_grad()
        saved["a"] = output

    handle = layer.register_forward_hook(keep)
    try:
        with torch.enable_grad():
            logits = model(images)
            pick = logits.argmax(1) if classes is None else torch.as_tensor(classes, device=logits.device)
            model.zero_grad(set_to_none=True)
            logits.gather(1, pick[:, None]).sum().backward()
    finally:
        handle.remove()
    a, g = saved["a"].detach().double(), saved["a"].grad.double()
    g2 = g * g
    denom = 2 * g2 + a.sum((2, 3), keepdim=True) * g2 * g
    alpha = torch.where(denom.abs() > EPS, g2 / torch.where(denom.abs() > EPS, denom, torch.ones_like(denom)), 0.0)
    weights = (alpha * torch.relu(g)).sum((2, 3), keepdim=True)
    cam = torch.relu((weights * a).sum(1, keepdim=True))
    cam = F.interpolate(cam, size=images.shape[2:], mode="bilinear", align_corners=False)[:, 0]
    top = cam.flatten(1).amax(1).clamp_min(EPS)[:, None, None]
    heat = (cam / top).float().cpu().numpy()
    prob = torch.softmax(logits.detach(), 1).gather(1, pick[:, None])[:, 0].cpu().numpy()
    return [ActivationMap(heat[i], int(pick[i]), float(prob[i])) for i in range(len(heat))]


def overlay(rgb: np.ndarray, heat: np.ndarray, strength: float = 0.5) -> np.ndarray:
    """``rgb`` (H, W, 3) float in [0, 1] with ``heat`` (H, W) over it in the
    jet colours (OpenCV's), as uint8 RGB."""
    import cv2

    colour = cv2.applyColorMap(np.clip(heat * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    out = (1 - strength) * np.clip(rgb, 0, 1) + strength * colour.astype(np.float32) / 255.0
    return np.clip(out * 255 + 0.5, 0, 255).astype(np.uint8)
