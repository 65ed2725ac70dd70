"""The default fit (no method named: flow for a rig with an exact rig model) through fit_frames, the loop of
`rigfit fit` and of the gateway's trainers, on the bundled sample rig:

- a clean single expression (the jaw opened to 80% of its range) is recovered to ratio2d < 0.15
  (rigfit_renderer.metric, the contract's metric);
- a damaged copy of the neutral frame (colour gain and offset, blur, a 2 px shift, noise, JPEG: this test's
  own damage, not the bench's) gives (nearly) the neutral pose: with head_motion false the face moves by
  below 10% of the jaw-open motion; with the default head_motion the 2 px shift is the head's to explain, and
  the expression (the pose without the head bone) stays within 0.5 px of neutral on average; no flag;
- a blank frame and a noise frame are flagged (no_face or low_confidence) and hold the neutral pose;
- confidence is in [0, 1] and high on the clean target.
"""

from __future__ import annotations

import importlib.util
import json

import cv2
import numpy as np
import pytest

from conftest import run_python
from rigfit_proto.registration import Registration
from rigfit_trainer.pipeline import fit_frames
from rigfit_trainer.options import parse_options
from rigfit_trainer.params import ControlSpace
from trainer_helpers import jaw_open_gt

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


def damaged(img: np.ndarray, seed: int = 7) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = img.astype(np.float32) * np.array([1.06, 0.95, 1.02]) + np.array([8.0, -5.0, 3.0])
    f = cv2.GaussianBlur(f, (0, 0), 0.8)
    f = cv2.warpAffine(f, np.float32([[1, 0, 2], [0, 1, -1]]), (img.shape[1], img.shape[0]),
                       borderMode=cv2.BORDER_REPLICATE)
    f += rng.normal(0, 3.0, f.shape).astype(np.float32)
    u8 = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", u8[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 70])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()


@needs_bpy
def test_default_fit_recovers_flags_and_holds(registered, tmp_path):
    from rigfit_renderer.metric import ratios_from_npz

    from rigfit_trainer.local_pool import LocalPool

    folder = registered("sample")
    rng = np.random.default_rng(3)
    reg = Registration.load(folder)
    space = ControlSpace(reg)
    gt = jaw_open_gt(reg, space)
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        target, neutral_img = pool.render(pool.add_rig(folder), space.to_poses([gt, space.neutral()]))
        frames = [("jaw.png", target), ("neutral-damaged.png", damaged(neutral_img)),
                  ("blank.png", np.zeros_like(target)),
                  ("noise.png", rng.integers(0, 256, target.shape, dtype=np.uint8))]
        # one frame per call: each starts from neutral (a sequence would warm-start from the previous fit)
        docs = [fit_frames(folder, [f], parse_options(None), pool).animation for f in frames]
        still = fit_frames(folder, [frames[1]], parse_options('{"head_motion": false}'), pool).animation["frames"][0]
    assert all(d["method"] == "flow" for d in docs)
    jaw, quiet, blank, noise = (d["frames"][0] for d in docs)
    for f in (jaw, quiet, blank, noise):
        assert 0.0 <= f["confidence"] <= 1.0
    assert jaw["flags"] == [] and jaw["confidence"] > 0.8, jaw
    assert quiet["flags"] == [], quiet
    assert blank["flags"] and set(blank["flags"]) <= {"no_face", "low_confidence"}, blank
    assert noise["flags"] and set(noise["flags"]) <= {"no_face", "low_confidence"}, noise
    neutral_pose = space.to_pose(space.neutral()).model_dump(mode="json")
    head = reg.head_bone
    assert head in quiet["bones"], "head_motion is on by default: the head bone is fitted"
    expression = {b: ch for b, ch in quiet["bones"].items() if b != head}  # the face without the head's motion
    poses = [neutral_pose, space.to_pose(gt).model_dump(mode="json")] + \
        [{"bones": f["bones"], "shape_keys": f["shape_keys"]} for f in (jaw, blank, noise)] + \
        [{"bones": expression, "shape_keys": quiet["shape_keys"]}, {"bones": still["bones"], "shape_keys": {}}]
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    run_python(["-m", "rigfit_renderer.metric", folder, tmp_path / "poses.json", tmp_path / "faces.npz"], timeout=120)
    m = ratios_from_npz(tmp_path / "faces.npz", fit=2, gt=1, neutral=0)
    print(f"default fit of the opened jaw: ratio2d {m['ratio2d']:.3f}, ratio3d {m['ratio3d']:.3f}, "
          f"confidence {jaw['confidence']}; damaged neutral confidence {quiet['confidence']}")
    assert m["ratio2d"] < 0.15, m
    # the damaged neutral frame without head motion: the fitted face moves by < 10% of what the opened jaw
    # moves; with it (the default) the expression stays within half a pixel of neutral on average
    q = ratios_from_npz(tmp_path / "faces.npz", fit=6, gt=0, neutral=1)  # |fit - neutral| / |gt - neutral|
    assert q["ratio2d"] < 0.1 and still["flags"] == [], (q, still["flags"])
    e = ratios_from_npz(tmp_path / "faces.npz", fit=5, gt=0, neutral=1)
    assert e["abs2d_px"] < 0.5, e
    for i in (3, 4):  # blank and noise hold neutral exactly
        assert ratios_from_npz(tmp_path / "faces.npz", fit=i, gt=0, neutral=1)["ratio2d"] < 1e-6
