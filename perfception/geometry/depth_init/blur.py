"""Motion-blur detection: the variance of the Laplacian of the grey image
(Pertuz et al. 2013; PeRFception drops ScanNet frames below 10)."""

from __future__ import annotations

import cv2
import numpy as np


def laplacian_variance(color: np.ndarray) -> float:
    """Variance of the 3x3 Laplacian of an (H, W, 3) uint8 RGB image's grey
    levels (0-255 scale). Sharp indoor frames score hundreds, blurred ones
    single digits; the value depends on resolution, so compare at the
    resolution frames are captured at."""
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY) if color.ndim == 3 else color
    _, std = cv2.meanStdDev(cv2.Laplacian(gray, cv2.CV_64F))
    return float(std[0, 0] ** 2)
