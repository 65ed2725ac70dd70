"""Shape keys fitted beside the bones on a real hybrid rig: godette (4 brow bones + 15 shape keys, VRM).

The target is the render of one shape key at 0.8 (everything else neutral); a fit on the WHOLE space (bone
rows, then key rows; rigfit_trainer.params) from neutral must recover the key's value within 0.15:
approximator (passes=1, about 450 renders, 10-20 s on 2 cores) and flow (through the rig model's key rows,
10 renders). One LocalPool(workers=2) for the module.
"""

from __future__ import annotations

import importlib.util
import time

import cv2
import numpy as np
import pytest

from rigfit_proto.registration import Registration
from rigfit_trainer.imaging import pixel_loss, prepare
from rigfit_trainer.methods.base import Budget
from rigfit_trainer.params import ControlSpace, key_neutrals

cv2.setNumThreads(1)
pytestmark = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")
KEY = "Face/target_11"


@pytest.fixture(scope="module")
def godette(registered):
    """(folder, registration, space, render, target, gt u, neutral render) with the pool up for the module."""
    from rigfit_trainer.local_pool import LocalPool

    folder = registered("godette")
    reg = Registration.load(folder)
    space = ControlSpace(reg, key_neutral=key_neutrals(folder))
    assert space.n_bones == 4 and len(space.key_names) == 15
    gt = space.neutral()
    gt[space.names.index(KEY), 0] = 0.8
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        rig = pool.add_rig(folder)

        def render(us):
            return pool.render(rig, space.to_poses(us))

        target, neutral_img = render([gt, space.neutral()])
        yield folder, reg, space, render, target, gt, neutral_img


def _method(name: str, folder, reg):
    from rigfit_trainer.methods.base import RegContext
    from rigfit_trainer.pipeline import build_method

    opts = {"approximator": {"passes": 1}, "flow": {"passes": 9}}[name]
    return build_method(name, opts, RegContext.load(folder, reg))  # as rigfit fit builds it


@pytest.mark.parametrize("name, renders", [("approximator", 700), ("flow", 10)])
def test_fit_recovers_one_shape_key(godette, name, renders):
    folder, reg, space, render, target, gt, neutral_img = godette
    t0 = time.monotonic()
    res = _method(name, folder, reg).fit(target, space, render, Budget(renders=renders))
    pose = space.to_pose(res.u)
    value = pose.shape_keys[KEY]
    others = max(abs(v) for k, v in pose.shape_keys.items() if k != KEY)
    print(f"{name} on godette: {KEY} = {value:.3f} (GT 0.8), other keys <= {others:.3f}, {res.renders} renders, "
          f"{time.monotonic() - t0:.1f} s, loss {res.loss:.5f} (neutral "
          f"{pixel_loss(prepare(neutral_img), prepare(target)):.5f})")
    assert res.renders <= renders
    assert abs(value - 0.8) < 0.15
    assert np.isclose(space.from_pose({}, 1.0, pose.shape_keys)[space.n_bones:], res.u[space.n_bones:]).all()
