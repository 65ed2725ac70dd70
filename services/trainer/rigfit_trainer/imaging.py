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


FLAT_BLUR = 3.0  # px of a 256-pixel frame: the blur before colours are compared (noise, flow's errors)
FLAT_SLOPE = 0.5  # levels per px: the reference is "flat" below this slope (after the blur)
CLIP_NOISE = 6.0  # levels: what noise and JPEG leave of a clipped black (white), blurred
CLIPPED_SHARE = 0.001  # of the frame: at 0 (255) in a channel, that many pixels or more mean the grade clipped it
MIN_GRADE = 3.0  # levels: the pairs' median difference below which a channel is taken as ungraded
COLOUR_GAIN = 0.5  # a channel's map is applied only where it lowers the pairs' median residual by this share


def match_colour(img: np.ndarray, reference: np.ndarray, coords: np.ndarray,
                 valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A colour grade of the whole frame undone: `img` (H, W, 3) uint8 RGB mapped into the colours of
    `reference` by a gain and an offset per channel, fitted (least squares, refitted without outliers) on
    pixel pairs of `reference` and img moved onto it (`coords`: (H, W, 2) float32 cv2.remap coordinates into
    img, e.g. their optical flow; `valid`: (H, W) bool where that motion is trusted), blurred, where the
    reference is flat (what the motion leaves misaligned changes little there), img is neither clipped nor
    near a clipped pixel, and not near where the reference is at 0 (255) with blurred img within CLIP_NOISE
    of it (a render's empty background that the grade clipped: noise and JPEG lift it off 0). A channel keeps
    its colours unless the pairs differ by MIN_GRADE levels (median) and its map lowers that by COLOUR_GAIN
    (a clean frame's expression or turned head is no grade). Returns (the mapped image (img itself when no
    channel is graded), (2, 3) the range that a reference-coloured image must be clamped to, `clamp`, to lose
    what the grade's clipping lost in img)."""
    import cv2

    sigma = FLAT_BLUR * max(img.shape[:2]) / 256.0
    f = img.astype(np.float32)
    moved = cv2.remap(f, coords, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    fb, rb = (cv2.GaussianBlur(x, (0, 0), sigma) for x in (moved, reference.astype(np.float32)))
    gray = cv2.cvtColor(rb, cv2.COLOR_RGB2GRAY)
    flat = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1)) <= 8.0 * FLAT_SLOPE
    reach = 2 * int(np.ceil(4.0 * sigma)) + 1  # the blur's reach: a pixel this close to a clipped one is not
    # linear in it
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (reach, reach))
    gain, offset = np.ones(3, np.float32), np.zeros(3, np.float32)  # img = gain * reference + offset
    bounds = np.array([[0.0] * 3, [255.0] * 3], np.float32)
    least = CLIPPED_SHARE * img.shape[0] * img.shape[1]  # a few stray 0s or 255s are no clipping
    for c in range(3):
        inside = cv2.erode(((img[..., c] > 0) & (img[..., c] < 255)).astype(np.uint8), kernel)
        ok = flat & valid & cv2.remap(inside, coords, None, cv2.INTER_NEAREST, borderValue=0).astype(bool)
        ref_c, tgt_c = reference[..., c], fb[..., c]  # the render black (white) and the target too, but for noise:
        lost = ((ref_c == 0) & (tgt_c <= CLIP_NOISE)) | ((ref_c == 255) & (tgt_c >= 255 - CLIP_NOISE))
        ok &= ~cv2.dilate(lost.astype(np.uint8), kernel).astype(bool)  # a clip that the grade may hide
        x, y = rb[..., c][ok], fb[..., c][ok]
        if len(x) < 100 or x.std() < 2.0:
            continue
        g, o = np.polyfit(x, y, 1)
        res = np.abs(y - (g * x + o))
        keep = res <= 3.0 * 1.4826 * np.median(res) + 1.0
        if keep.sum() >= 100:
            g, o = np.polyfit(x[keep], y[keep], 1)
        plain, fitted = float(np.median(np.abs(y - x))), float(np.median(np.abs(y - (g * x + o))))
        if not 0.2 < g < 5.0 or plain < MIN_GRADE or not fitted < (1 - COLOUR_GAIN) * plain:
            continue  # no grade, or none the pairs can tell from shading and what the motion left misaligned
        gain[c], offset[c] = g, o
        lo, hi = (0.0 - o) / g, (255.0 - o) / g  # the reference's levels the grade clipped
        bounds[0, c] = max(0.0, lo) if np.count_nonzero(img[..., c] == 0) >= least else 0.0
        bounds[1, c] = min(255.0, hi) if np.count_nonzero(img[..., c] == 255) >= least else 255.0
    if np.all(gain == 1) and np.all(offset == 0):
        return img, bounds  # no channel graded: img itself
    bounds = np.rint(bounds)  # the levels `clamp` clips the views to, and the mapped target with them
    mapped = np.clip(np.rint((f - offset) / gain), bounds[0], bounds[1]).astype(np.uint8)
    return mapped, bounds


def clamp(img: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 clamped per channel to `bounds` (2, 3) (match_colour)."""
    if not (bounds[0] > 0).any() and not (bounds[1] < 255).any():
        return img
    return np.clip(img, bounds[0], bounds[1]).astype(np.uint8)


def pixel_loss(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two prepared images."""
    return float(np.abs(a - b).mean())


def affine_loss(view: np.ndarray, goal: np.ndarray) -> float:
    """pixel_loss of the goal mapped onto the view by its best global gain and offset (least squares): what
    the view leaves unexplained of the goal, blind to a colour or brightness change of the whole frame."""
    a = np.stack([goal.ravel(), np.ones(goal.size)], axis=1).astype(np.float64)
    coef = np.linalg.lstsq(a, view.ravel().astype(np.float64), rcond=None)[0]
    return float(np.abs((a @ coef).reshape(view.shape) - view).mean())

