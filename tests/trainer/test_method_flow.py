"""Method "flow" (methods/flow.py): dense flow + robust LM through the rig model + render-in-the-loop.

(a) No Blender: options are checked; a registration without an exact rig model (a copy of the sample's with
    rig_model.exact false, or without rig_model.npz) and a missing reg_dir raise the clear ValueError; the
    point z-buffer hides a vertex behind another.
(b) Real, the sample rig through LocalPool(workers=2): the jaw opened to 80% of its rotation range (as
    test_methods_search), all controls free, 30 renders: never worse than neutral, ratio2d below 0.3
    (rigfit_renderer.metric).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import time

import cv2
import numpy as np
import pytest

from conftest import run_python
from rigfit_proto.registration import Registration
from rigfit_trainer.imaging import pixel_loss, prepare
from rigfit_trainer.methods import flow
from rigfit_trainer.methods.base import Budget, RegContext
from rigfit_trainer.params import ControlSpace
from trainer_helpers import jaw_open_scene

cv2.setNumThreads(1)
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


def test_options_are_checked():
    with pytest.raises(ValueError, match="unknown option"):
        flow.Method(bogus=1)
    with pytest.raises(ValueError, match="passes"):
        flow.Method(passes=0)
    with pytest.raises(ValueError, match="dis_preset"):
        flow.Method(dis_preset="slow")
    with pytest.raises(ValueError, match="min_gain"):
        flow.Method(min_gain=-0.1)


def test_visibility_hides_the_point_behind():
    px = np.array([[10.0, 10.0], [10.5, 10.2], [40.0, 40.0], [-3.0, 5.0]])
    depth = np.array([1.0, 2.0, 5.0, 1.0])  # the second is behind the first; the fourth is off-image
    assert flow.visible(px, depth, (64, 64), cell=3.0, tol=0.1).tolist() == [True, False, True, False]


@needs_bpy
def test_needs_an_exact_rig_model(registered, tmp_path):
    folder = registered("sample")
    space = ControlSpace(Registration.load(folder))
    target = np.zeros((256, 256, 3), np.uint8)
    with pytest.raises(ValueError, match="registration context"):
        flow.Method().fit(target, space, lambda us: [], Budget(renders=5))
    inexact = tmp_path / "inexact"
    shutil.copytree(folder, inexact)
    doc = json.loads((inexact / "registration.json").read_text())
    doc["rig_model"] = {**doc["rig_model"], "exact": False, "reason": "constraints (faked)"}
    (inexact / "registration.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"needs an exact rig model .*constraints \(faked\).*use approximator"):
        flow.Method(RegContext.load(inexact)).fit(target, space, lambda us: [], Budget(renders=5))
    (inexact / "registration.json").write_text(json.dumps({**doc, "rig_model": {**doc["rig_model"], "exact": True}}))
    (inexact / "rig_model.npz").unlink()
    with pytest.raises(ValueError, match="needs an exact rig model .*use approximator"):
        flow.Method(RegContext.load(inexact)).fit(target, space, lambda us: [], Budget(renders=5))


@needs_bpy
def test_real_fit_of_an_opened_jaw(registered, tmp_path):
    from rigfit_renderer.metric import ratios_from_npz
    folder = registered("sample")
    with jaw_open_scene(folder) as (reg, space, render, gt):
        target, neutral_img = render([gt, space.neutral()])
        t0 = time.monotonic()
        res = flow.Method(RegContext.load(folder), passes=29).fit(target, space, render, Budget(renders=30))
        seconds = time.monotonic() - t0
    neutral_loss = pixel_loss(prepare(neutral_img), prepare(target))
    assert res.renders <= 30
    assert res.loss <= neutral_loss
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps([p.model_dump(mode="json") for p in space.to_poses([space.neutral(), gt, res.u])]))
    run_python(["-m", "rigfit_renderer.metric", folder, poses, tmp_path / "faces.npz"], timeout=120)
    m = ratios_from_npz(tmp_path / "faces.npz", fit=2, gt=1, neutral=0)
    print(f"flow: loss {res.loss:.5f} (neutral {neutral_loss:.5f}), {res.renders} renders, {seconds:.1f} s, "
          f"ratio2d {m['ratio2d']:.3f}, ratio3d {m['ratio3d']:.3f}, jaw u {res.u[space.names.index('jaw'), 3]:.3f} (GT {gt[space.names.index('jaw'), 3]:.3f})")
    assert m["ratio2d"] < 0.3, m
