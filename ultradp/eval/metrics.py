"""Image metrics of brief §6."""

from __future__ import annotations

import cv2
import numpy as np


def ssim(a: np.ndarray, b: np.ndarray, blur_sigma_px: float = 2.0, window: int = 7) -> float:
    """Mean SSIM of two uint8 images after a Gaussian blur of σ = ``blur_sigma_px`` (so that
    identical speckle does not dominate), with a ``window``×``window`` uniform window."""
    x, y = (cv2.GaussianBlur(np.asarray(img, np.float64), (0, 0), blur_sigma_px) for img in (a, b))
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mean = lambda img: cv2.blur(img, (window, window))  # noqa: E731
    mx, my = mean(x), mean(y)
    vx, vy, cxy = mean(x * x) - mx * mx, mean(y * y) - my * my, mean(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return float(s.mean())
