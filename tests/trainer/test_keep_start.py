"""Method flow's start candidate (`keep_start`, methods/flow.py `_keep_start`), with keep_start 0.15.

Real, the sample rig through LocalPool(workers=2), with the head row: a neutral frame damaged as a deepfake
damages it (colour gain and offset, blur, a whole-frame shift, noise, JPEG) comes back EXACTLY neutral from a
neutral start (what the face change explained beyond the frame's similarity is below `keep_start`); the same
damage on an opened jaw still fits the jaw (its gain is far above the threshold). With the default (0) the
start is the fit only where it is strictly better.
"""

from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from rigfit_proto.registration import Registration
from rigfit_trainer.methods.base import Budget, RegContext
from rigfit_trainer.methods.flow_options import FlowOptions
from rigfit_trainer.params import ControlSpace, head_row
from trainer_helpers import jaw_open_gt

pytestmark = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


def _damaged(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    f = img.astype(np.float32) * np.float32([1.06, 0.95, 1.0]) + np.float32([8, -5, 3])
    f = cv2.GaussianBlur(f, (0, 0), 1.0)
    f = cv2.warpAffine(f, np.float32([[1, 0, 2], [0, 1, 1]]), (w, h), borderMode=cv2.BORDER_REPLICATE)
    f += np.random.default_rng(3).normal(0, 3, f.shape).astype(np.float32)
    ok, buf = cv2.imencode(".jpg", np.clip(np.rint(f), 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 60])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)


def test_a_damaged_neutral_frame_comes_back_neutral_and_a_damaged_jaw_still_opens(registered):
    from rigfit_trainer.local_pool import LocalPool
    from rigfit_trainer.pipeline import build_method

    folder = registered("sample")
    reg = Registration.load(folder)
    space = ControlSpace(reg, head=head_row(reg, folder))
    gt = jaw_open_gt(reg, space, frac=0.5)
    jaw = space.names.index("jaw")
    threshold = 0.15
    assert FlowOptions.parse({}).keep_start == 0.0  # off by default (docs/fitting.md)
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        rig = pool.add_rig(folder)
        render = lambda us: pool.render(rig, space.to_poses(us))  # noqa: E731
        neutral, opened = render([space.neutral(), gt])
        fits = {}
        for name, img in (("neutral", neutral), ("jaw", opened)):
            method = build_method("flow", {"keep_start": threshold}, RegContext.load(folder, reg))
            fits[name] = (method.fit(_damaged(img), space, render, Budget(renders=40)), method)
    res, method = fits["neutral"]
    print(f"damaged neutral: gain {method.start_gain:.4f} (keep_start {threshold}), similarity {method.similarity}")
    assert method.start_gain is not None and method.start_gain < threshold, method.start_gain
    assert np.array_equal(res.u, space.neutral()), np.abs(res.u - space.neutral()).max()
    assert np.allclose(method.similarity[:2], (2, 1), atol=0.75), method.similarity  # the shift is the frame's
    res, method = fits["jaw"]
    print(f"damaged jaw: gain {method.start_gain:.4f}, jaw u {res.u[jaw, 3]:.3f} (GT {gt[jaw, 3]:.3f}, "
          f"neutral {space.neutral()[jaw, 3]:.3f})")
    assert method.start_gain > 2 * threshold, method.start_gain
    start, want = space.neutral()[jaw, 3], gt[jaw, 3]
    assert abs(res.u[jaw, 3] - want) < 0.5 * abs(want - start), (res.u[jaw, 3], want, start)
