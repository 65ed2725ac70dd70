"""Image files on disk (OpenCV): PNGs of renders (RGB uint8) and impact maps (uint16 gray)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write (H, W, 3) uint8 RGB, (H, W) uint8 or (H, W) uint16 as PNG."""
    import cv2

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    data = img[:, :, ::-1] if img.ndim == 3 else img
    if not cv2.imwrite(str(path), np.ascontiguousarray(data)):
        raise OSError(f"could not write {path}")


def read_png(path: str | Path) -> np.ndarray:
    """Inverse of write_png: (H, W, 3) RGB or (H, W) gray, dtype as stored."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"could not read {path}")
    return img[:, :, 2::-1] if img.ndim == 3 else img
