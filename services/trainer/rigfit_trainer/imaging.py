"""Image preprocessing shared by the fitters: the thesis's comparison space (gray, Gaussian k7 sigma 5)."""

from __future__ import annotations

import numpy as np

BLUR_KERNEL, BLUR_SIGMA = 7, 5.0


def prepare(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W) float32 gray in [0, 1], blurred (kernel 7, sigma 5)."""
    import cv2

    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {img.dtype} {img.shape}")
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    return cv2.GaussianBlur(gray, (BLUR_KERNEL, BLUR_KERNEL), BLUR_SIGMA)


def pixel_loss(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two prepared images."""
    return float(np.abs(a - b).mean())


def affine_loss(view: np.ndarray, goal: np.ndarray) -> float:
    """pixel_loss of the goal mapped onto the view by its best global gain and offset (least squares): what
    the view leaves unexplained of the goal, blind to a colour or brightness change of the whole frame."""
    a = np.stack([goal.ravel(), np.ones(goal.size)], axis=1).astype(np.float64)
    coef = np.linalg.lstsq(a, view.ravel().astype(np.float64), rcond=None)[0]
    return float(np.abs((a @ coef).reshape(view.shape) - view).mean())

