"""Flow at full resolution (flow option `full_flow`, off by default): OpenCV's medium DIS preset stops at half
resolution, where a few pixels of motion of a small feature (a mouth corner on a 60-pixel face) are smoothed
away."""

from __future__ import annotations

import types

import cv2
import numpy as np
import pytest

from rigfit_trainer.methods.flow import Method
from rigfit_trainer.methods.flow_options import FlowOptions
from rigfit_trainer.methods.flow_setup import dense_flow


def _frames() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured 256 x 256 frame and the same with an 8 x 8 patch moved 3 px right -> (view, target, mask)."""
    rng = np.random.default_rng(0)
    g = cv2.GaussianBlur(rng.uniform(0, 255, (256, 256)).astype(np.float32), (0, 0), 1.5)
    g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX)
    view = np.dstack([g] * 3).astype(np.uint8)
    target = view.copy()
    target[124:132, 127:135] = view[124:132, 124:132]
    mask = np.zeros((256, 256), bool)
    mask[125:131, 128:134] = True
    return view, target, mask


def test_full_resolution_follows_a_small_feature_better():
    view, target, mask = _frames()
    s, o = types.SimpleNamespace(scale=1.0), FlowOptions()
    err = {}
    for full in (False, True):
        _, fwd, _ = dense_flow(s, view, target, o, back=False, full=full)
        err[full] = float(np.linalg.norm(fwd[mask] - np.array([3.0, 0.0]), axis=1).mean())
    print("endpoint error at the moved patch (px): half resolution", round(err[False], 2), "full", round(err[True], 2))
    assert err[True] < 0.7 * err[False], err


@pytest.mark.parametrize("mode, cold, warm", [("cold", True, False), ("always", True, True), ("never", False, False)])
def test_full_flow_applies_where_the_option_says(mode, cold, warm):
    o = Method(full_flow=mode).given
    assert o.full(warm=False) == cold and o.full(warm=True) == warm
    assert Method().given.full_flow == "never"  # off by default: docs/fitting.md
