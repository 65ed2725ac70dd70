"""A colour grade of the whole frame (a gain and an offset per channel, the darks clipped) is not the face's.

(a) No Blender: imaging.match_colour maps a graded, misaligned image (moved onto the reference by the given
    motion) back into the reference's colours where the grade did not clip it, and `clamp` clips the
    reference where the grade clipped the image; an ungraded image is left as it is.
(b) kaiju (a bust, dark skin on a black background, no static vertex): its neutral frame under three grades
    comes back neutral from the default fit. A gray image normalised as a whole keeps a per-channel grade as a
    change of shading between differently coloured regions, and the clipped darks as a change of shape.
(c) the same under noise and JPEG, which lift the clipped black background off 0 (a grade is still found, in
    the synthetic frame and on kaiju, whose frame drifted 0.088 px before).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from rigfit_trainer.imaging import clamp, match_colour
from trainer_helpers import neutral_scene

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")

# (gain per channel, offset per channel): grades a deepfake's colour correction may apply
GRADES = [((1.077, 0.982, 0.945), (-19.8, -5.0, -18.9)), ((1.098, 1.035, 1.076), (-21.9, -14.2, -9.3)),
          ((0.975, 0.912, 1.016), (-12.5, -9.7, -10.1))]


def _grade(img: np.ndarray, gain, offset) -> np.ndarray:
    return np.clip(np.rint(img.astype(np.float32) * np.float32(gain) + np.float32(offset)), 0, 255).astype(np.uint8)


def test_a_grade_is_undone_where_it_did_not_clip_and_the_reference_clipped_where_it_did():
    rng = np.random.default_rng(0)
    ref = np.zeros((128, 128, 3), np.uint8)  # flat patches of every shade, dark ones too, on black
    for i in range(4):
        for j in range(4):
            ref[8 + 30 * i:32 + 30 * i, 8 + 30 * j:32 + 30 * j] = rng.integers(0, 200, 3)
    gain, offset = (1.1, 0.9, 1.05), (-14.0, 6.0, -9.0)
    graded = np.roll(_grade(ref, gain, offset), (2, -1), axis=(0, 1))  # and 2 px of misalignment
    h, w = ref.shape[:2]
    grid = np.dstack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
    everywhere = np.ones((h, w), bool)
    undo = grid + np.float32([-1, 2])  # (x, y): where each reference pixel is in the graded image
    mapped, bounds = match_colour(graded, ref, undo, everywhere)
    inner = np.zeros((128, 128), bool)
    for i in range(4):
        for j in range(4):
            inner[14 + 30 * i:28 + 30 * i, 12 + 30 * j:28 + 30 * j] = True  # patch interiors, either alignment
    assert np.allclose(bounds[0], [14.0 / 1.1, 0.0, 9.0 / 1.05], atol=1.0) and np.all(bounds[1] == 255)
    unshifted = np.roll(mapped, (-2, 1), axis=(0, 1))
    assert np.abs(unshifted.astype(int) - clamp(ref, bounds))[inner].max() <= 2  # the clipped darks too
    same, none = match_colour(ref, ref, grid, everywhere)
    assert np.array_equal(same, ref) and np.array_equal(clamp(ref, none), ref)
    expression = ref.copy()
    expression[38:62, 38:62] = (200, 30, 30)  # one region changed, no grade: nothing is mapped
    kept, none = match_colour(expression, ref, grid, everywhere)
    assert np.array_equal(kept, expression) and np.all(none == [[0] * 3, [255] * 3])


@needs_bpy
def test_a_graded_neutral_frame_comes_back_neutral(registered):
    from rigfit_trainer.methods.base import Budget, RegContext
    from rigfit_trainer.pipeline import build_method

    folder = registered("kaiju")
    with neutral_scene(folder) as (reg, space, render, neutral, drift):
        for gain, offset in GRADES:
            method = build_method("flow", {}, RegContext.load(folder, reg))
            px = drift(method.fit(_grade(neutral, gain, offset), space, render, Budget(renders=60)).u)
            print(f"grade {gain} {offset}: drift {px.mean():.3f} px (max {px.max():.2f})")
            assert px.mean() < 0.02, (gain, offset, px.mean())


def _jpeg(img: np.ndarray, rng: np.random.Generator, quality: int = 60) -> np.ndarray:
    import cv2

    noisy = np.clip(np.rint(img + rng.normal(0.0, 3.0, img.shape)), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", noisy[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()


def test_a_grade_is_found_when_noise_and_jpeg_lift_its_clipped_black_off_zero():
    """Half the frame is a black background the grade clips; noise and JPEG leave it at 1-5 levels, not 0,
    so those pairs look unclipped and would hide the grade."""
    rng = np.random.default_rng(1)
    ref = np.zeros((128, 128, 3), np.uint8)
    for i in range(2):
        for j in range(4):
            ref[8 + 30 * i:32 + 30 * i, 8 + 30 * j:32 + 30 * j] = rng.integers(30, 200, 3)
    gain, offset = (0.975, 0.912, 1.016), (-12.5, -9.7, -10.1)
    graded = _jpeg(_grade(ref, gain, offset), rng)
    h, w = ref.shape[:2]
    grid = np.dstack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
    mapped, bounds = match_colour(graded, ref, grid, np.ones((h, w), bool))
    assert mapped is not graded, "the grade was not found"
    inner = np.zeros((h, w), bool)
    for i in range(2):
        for j in range(4):
            inner[12 + 30 * i:28 + 30 * i, 12 + 30 * j:28 + 30 * j] = True
    err = np.abs(mapped.astype(int) - ref)[inner]
    assert np.median(err) <= 2, np.median(err)


@needs_bpy
def test_a_graded_neutral_frame_under_noise_and_jpeg_comes_back_neutral(registered):
    """kaiju's black background, clipped by the grade, is lifted off 0 by the noise and the JPEG."""
    from rigfit_trainer.methods.base import Budget, RegContext
    from rigfit_trainer.pipeline import build_method

    folder = registered("kaiju")
    with neutral_scene(folder) as (reg, space, render, neutral, drift):
        gain, offset = GRADES[2]
        target = _jpeg(_grade(neutral, gain, offset), np.random.default_rng(9), quality=64)
        method = build_method("flow", {}, RegContext.load(folder, reg))
        px = drift(method.fit(target, space, render, Budget(renders=60)).u)
        print(f"grade {gain} {offset}, noise and JPEG: drift {px.mean():.3f} px (max {px.max():.2f})")
        assert px.mean() < 0.05, px.mean()
