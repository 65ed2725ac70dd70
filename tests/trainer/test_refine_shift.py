"""flow_setup.refine_shift: the sub-pixel remainder of a whole-frame shift, by ECC (no Blender).

The start candidate of `_keep_start` is the start's render under a similarity that a flow measured to about a
tenth of a pixel; what is left is found here so that a damaged neutral frame's start explains it, not a face
change. A textured frame moved by a known sub-pixel shift (cubic) gives that shift back to 0.07 px; an
unmoved one gives none.
"""

from __future__ import annotations

import types

import cv2
import numpy as np

from rigfit_trainer.methods.flow_setup import refine_shift


def _frame() -> np.ndarray:
    rng = np.random.default_rng(0)
    img = np.zeros((128, 128, 3), np.float32)
    cv2.circle(img, (64, 60), 40, (140, 110, 90), -1)
    img += cv2.GaussianBlur(rng.uniform(0, 60, img.shape).astype(np.float32), (0, 0), 2.0)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_a_sub_pixel_shift_of_the_whole_frame_is_measured():
    s = types.SimpleNamespace(scale=0.5, centre=(64.0, 64.0))  # a 128-pixel frame
    view = _frame()
    for want in ((0.4, -0.3), (-0.15, 0.25)):
        target = cv2.warpAffine(view, np.float32([[1, 0, want[0]], [0, 1, want[1]]]), (128, 128),
                                flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        got = refine_shift(s, view, target, 1.5)
        assert got is not None and np.allclose(got, [want[0], want[1], 0.0, 0.0], atol=0.07), (want, got)
    still = refine_shift(s, view, view, 1.5)
    assert still is not None and np.abs(still).max() < 0.01, still
