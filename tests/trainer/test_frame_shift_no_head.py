"""A rig fitted without a head row (a control rig's head follows constraints; `head_motion: false`) whose view
shows fewer than 20 usable anchors (vertices no facial control moves): its similarity S was held at 0, so a
shift of the whole frame went into the face controls (the Rigify zoo rig's damaged neutral frame drifted
0.9 px, docs/control_rigs.md). A shift that the face's flow agrees on is now the frame's. The same rig with its
head control's row (docs/control_rigs.md, "Head motion on a control rig"): the shift moves neither."""

from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from trainer_helpers import neutral_scene

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


@needs_bpy
@pytest.mark.parametrize("HEAD", [False, True], ids=["no head row", "the head control's row"])
def test_a_shifted_neutral_frame_of_a_rig_without_anchors_is_the_frames_shift(registered, HEAD):
    from rigfit_trainer.methods.base import Budget, RegContext
    from rigfit_trainer.pipeline import build_method

    folder = registered("rigify")
    with neutral_scene(folder, head=HEAD) as (reg, space, render, neutral, drift):
        assert (space.head_row is not None) == HEAD
        h, w = neutral.shape[:2]
        for dx, dy in ((-3, 2), (2, -1)):
            shifted = cv2.warpAffine(neutral, np.float32([[1, 0, dx], [0, 1, dy]]), (w, h),
                                     borderMode=cv2.BORDER_REPLICATE)
            method = build_method("flow", {}, RegContext.load(folder, reg))
            px = drift(method.fit(shifted, space, render, Budget(renders=60)).u)
            print(f"shift ({dx}, {dy}): drift {px.mean():.3f} px, S {np.round(method.similarity, 3)}")
            assert px.mean() < 0.05, (dx, dy, px.mean())
            assert np.allclose(method.similarity[:2], (dx, dy), atol=0.3), method.similarity
