"""How far to trust a frame's fit: `confidence` (0..1) and `flags` (docs/contract.md animation JSON).

    check = FaceCheck(neutral_img)            # once per rig and control set
    if check.no_face(target): ...             # before fitting: skip, hold the start pose, flag "no_face"
    confidence, flags = check.assess(target, fit_img)

Both compare images by normalised cross-correlation (NCC) of gray, Gaussian-blurred (sigma `BLUR`) pixels
inside the FACE BOX: the bounding box of the neutral render's non-background pixels (background = its corner
colour), padded by 10%. NCC ignores a global gain and offset (a deepfake's colour damage), so:

- `no_face`: the target's NCC with the NEUTRAL render is below NO_FACE_NCC, or the target is flat inside the
  box (std < FLAT_STD gray levels). The threshold's measured margins: docs/fitting.md, "confidence".
- confidence = clip((NCC(fit render, target) - LOW) / (HIGH - LOW), 0, 1): a fit that explains the target
  reaches NCC ~0.97+ (1.0 on a clean target fitted exactly); `low_confidence` when confidence < 0.5 (NCC below
  the midpoint 0.8), e.g. another character's face fitted with this rig.
These are image-space checks: they do not see errors the renders cannot show (depth, hidden vertices).
"""

from __future__ import annotations

import numpy as np

BLUR = 2.0  # px: Gaussian sigma before comparing
NO_FACE_NCC = 0.5
FLAT_STD = 2.0  # gray levels
LOW, HIGH = 0.65, 0.95  # fit NCC mapped to confidence 0 and 1
LOW_CONFIDENCE = 0.5


def _gray(img: np.ndarray) -> np.ndarray:
    import cv2

    g = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    return cv2.GaussianBlur(g, (0, 0), BLUR)


def face_box(neutral_img: np.ndarray) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) of the neutral render's non-background pixels, padded by 10% (the whole frame if none)."""
    img = neutral_img[..., :3].astype(np.int16)
    mask = np.abs(img - img[0, 0]).max(axis=2) > 6
    h, w = mask.shape
    if mask.sum() < 16:
        return 0, h, 0, w
    ys, xs = np.nonzero(mask)
    py, px = int(0.1 * (np.ptp(ys) + 1)), int(0.1 * (np.ptp(xs) + 1))
    return max(int(ys.min()) - py, 0), min(int(ys.max()) + py + 1, h), max(int(xs.min()) - px, 0), \
        min(int(xs.max()) + px + 1, w)


class FaceCheck:
    """The checks of one rig's neutral render (module docstring)."""

    def __init__(self, neutral_img: np.ndarray):
        self.box = face_box(neutral_img)
        self._neutral = self._crop(neutral_img)

    def _crop(self, img: np.ndarray) -> np.ndarray:
        y0, y1, x0, x1 = self.box
        return _gray(img)[y0:y1, x0:x1]

    @staticmethod
    def _ncc(a: np.ndarray, b: np.ndarray) -> float:
        a, b = a - a.mean(), b - b.mean()
        den = float(np.sqrt((a * a).sum() * (b * b).sum()))
        return float((a * b).sum()) / den if den > 1e-9 else 0.0

    def likeness(self, target: np.ndarray) -> float:
        """NCC of the target with the neutral render in the face box."""
        return self._ncc(self._neutral, self._crop(target))

    def no_face(self, target: np.ndarray) -> bool:
        crop = self._crop(target)
        return float(crop.std()) < FLAT_STD or self._ncc(self._neutral, crop) < NO_FACE_NCC

    def assess(self, target: np.ndarray, fit_img: np.ndarray) -> tuple[float, list[str]]:
        """(confidence 0..1, flags) of a fit whose render is fit_img."""
        ncc = self._ncc(self._crop(fit_img), self._crop(target))
        confidence = float(np.clip((ncc - LOW) / (HIGH - LOW), 0.0, 1.0))
        return round(confidence, 4), (["low_confidence"] if confidence < LOW_CONFIDENCE else [])
