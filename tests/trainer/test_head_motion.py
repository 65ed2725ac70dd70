"""Head motion (job option `head_motion`, default on): the head bone as the last bone row of ControlSpace.

(a) No Blender: the row's layout and mapping (round trip, neutral, the `bones` option, head=None unchanged)
    and the approximator searching it first.
(b) The sample rig: head_row reads the registration's rig model (neutral channels, ranges, the location axis
    along the view locked, a connected head's location locked; None with its reason without a rig model, for
    a head bone it lacks or fixes; fit.head_for logs that and fits the face only); TorchRigModel with a head
    row matches the numpy reference (sample, kaiju, godette) and Blender's evaluated mesh (sample, kaiju) on
    random poses; the default fit (fit_frames, no options: flow) of a target with the head turned 10 degrees
    about its local Y and the jaw open recovers the head rotation within 2 degrees; head_motion false leaves
    the head out.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import shutil

import numpy as np
import pytest
import torch

from rigfit_proto.registration import Registration
from rigfit_proto.rig_model import RigModel, evaluate
from rigfit_trainer.fit import head_for
from rigfit_trainer.methods import approximator
from rigfit_trainer.methods.base import Budget
from rigfit_trainer.options import parse_options
from rigfit_trainer.params import (HEAD_LOCATION_FRACTION, HEAD_ROTATION_DEG, ControlSpace, HeadRow, head_row,
                                   key_neutrals, quat_mul)
from rigfit_trainer.rig_model import TorchRigModel
from test_params import _frame, hybrid_registration
from trainer_helpers import neutral_scene, torch_vs_blender
from test_rig_model_torch import reference

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")

HEAD = HeadRow(name="head", location=(0.0, 0.02, 0.0), rotation_quaternion=(0.98, 0.0, 0.199, 0.0),
               lo=(-0.03, -0.03, -0.03, -35.0, -35.0, -35.0), hi=(0.03, 0.03, 0.03, 35.0, 35.0, 35.0))


def _angle(q1, q2) -> float:
    q1, q2 = np.asarray(q1) / np.linalg.norm(q1), np.asarray(q2) / np.linalg.norm(q2)
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q1, q2)))))))


# -- (a) no Blender ---------------------------------------------------------------------------------------
def test_head_row_is_the_last_bone_row():
    reg = hybrid_registration()
    plain, space = ControlSpace(reg), ControlSpace(reg, head=HEAD)
    assert plain.head_row is None and ControlSpace(reg, head=None).names == plain.names
    assert space.names == ["a", "b", "head", "Face/A", "Face/B", "Body/C"]
    assert space.head_row == 2 and space.n_bones == 3 and space.bone_names == ["a", "b", "head"]
    np.testing.assert_array_equal(space.lo[2], HEAD.lo)
    np.testing.assert_array_equal(space.hi[2], HEAD.hi)
    for name in ("lo", "hi", "free", "u_neutral"):  # the other rows are today's rows
        ref, got = getattr(plain, name), getattr(space, name)
        np.testing.assert_array_equal(np.delete(got, 2, axis=0), ref)
    assert space.dim == plain.dim + 6


def test_head_row_neutral_and_round_trip():
    space = ControlSpace(hybrid_registration(), head=HEAD)
    neutral = space.to_pose(space.neutral())
    assert neutral.bones["head"].location == HEAD.location
    q = np.asarray(HEAD.rotation_quaternion) / np.linalg.norm(HEAD.rotation_quaternion)
    np.testing.assert_allclose(neutral.bones["head"].rotation_quaternion, q, atol=1e-15)
    rng = np.random.default_rng(4)
    u = np.where(space.free, rng.uniform(0, 1, space.shape), space.neutral())
    for expressiveness in (1.0, 0.5):
        bones, keys = _frame(space.to_pose(u, expressiveness))
        np.testing.assert_allclose(space.from_pose(bones, expressiveness, keys), u, atol=1e-9)
    # the head's channels are absolute: rotation = q_neutral * q(Euler XYZ deltas)
    v = space.neutral()
    v[2, 4] = 0.5 + 10 / 70  # +10 degrees about local Y
    got = space.to_pose(v).bones["head"]
    want = quat_mul(q, np.array([np.cos(np.radians(5)), 0, np.sin(np.radians(5)), 0]))
    np.testing.assert_allclose(got.rotation_quaternion, want, atol=1e-12)
    bones, _ = _frame(space.to_pose(v))
    del bones["head"]
    np.testing.assert_array_equal(space.from_pose(bones)[2], space.neutral()[2])  # head missing: neutral


def test_bones_option_and_the_head():
    reg = hybrid_registration()
    assert ControlSpace(reg, ["a", "Face/A"], head=HEAD).head_row is None  # not named: no head row
    some = ControlSpace(reg, ["head", "b"], head=HEAD)
    assert some.names == ["b", "head"] and some.head_row == 1
    with pytest.raises(ValueError, match="head_motion"):  # the head without a head row
        ControlSpace(reg, ["a", "head"])
    with pytest.raises(ValueError, match="also a facial control"):
        ControlSpace(reg, head=dataclasses.replace(HEAD, name="a"))


def test_approximator_searches_the_head_first():
    """Without an impact tree the rows would go in the space's order (head last): the head goes first."""
    space = ControlSpace(hybrid_registration(), head=HEAD)
    seen: list[int] = []

    def render(us):
        for u in us:
            changed = np.flatnonzero(np.abs(np.asarray(u) - space.neutral()).max(axis=1) > 0)
            seen.extend(int(c) for c in changed)
        return [np.zeros((8, 8, 3), np.uint8) for _ in us]

    approximator.Method(None, passes=1).fit(np.zeros((8, 8, 3), np.uint8), space, render,
                                                        Budget(renders=12))
    assert seen and seen[0] == space.head_row


def _model_folder(registered, tmp_path, name="sample"):
    src = registered(name)
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


# -- (b) the sample rig -----------------------------------------------------------------------------------
def test_head_row_of_the_sample_rig(registered, tmp_path, caplog):
    folder = registered("sample")
    reg = Registration.load(folder)
    assert reg.model_extra["head_channels"] == {"use_connect": False, "use_local_location": True}
    model = RigModel.load(folder)
    head = head_row(reg, folder)
    assert head is not None and head.name == reg.head_bone == "head" and head.note is None
    basis = model.bone_basis[model.bone_index("head")]
    np.testing.assert_allclose(head.location, basis[:3, 3], atol=0)
    np.testing.assert_allclose(head.rotation_quaternion, [1, 0, 0, 0], atol=1e-12)  # the sample's head: identity
    assert head.lo[3:] == (-HEAD_ROTATION_DEG,) * 3 and head.hi[3:] == (HEAD_ROTATION_DEG,) * 3
    d = head.hi[0]  # location: X and Y (the image plane); Z, the head's local axis along the view, locked
    assert head.lo[:3] == (-d, -d, 0.0) and head.hi[:3] == (d, d, 0.0)
    size = d / HEAD_LOCATION_FRACTION  # the head's size: close to registration's face_height (same region)
    assert 0.8 * reg.model_extra["face_height"] < size < 1.25 * reg.model_extra["face_height"]
    # the neutral u is exactly the neutral pose, head included
    space = ControlSpace(reg, head=head)
    pose = space.to_pose(space.neutral())
    assert pose.bones["head"].location == head.location
    assert pose.bones["head"].rotation_quaternion == head.rotation_quaternion
    for c in reg.facial_controls:
        assert pose.bones[c.name].location == tuple(c.neutral.location)
    # refusals, each with its reason
    copy = _model_folder(registered, tmp_path)
    why: list[str] = []
    assert head_row(reg.model_copy(update={"head_bone": "nope"}), copy, why) is None and "nope" in why[0]
    fixed = dataclasses.replace(model, bone_fixed=model.bone_fixed.copy())
    fixed.bone_fixed[model.bone_index("head")] = True
    fixed.save(copy)
    why = []
    assert head_row(reg, copy, why) is None and "constraints" in why[0]
    (copy / "rig_model.npz").unlink()
    why = []
    assert head_row(reg, copy, why) is None and "rig model" in why[0]
    # a job with head_motion on such a rig fits the face only, with a warning in the log (fit.head_for)
    with caplog.at_level(logging.WARNING, logger="rigfit.fit"):
        assert head_for(reg, copy, parse_options(None)) is None
    assert "head_motion" in caplog.text and "rig model" in caplog.text
    assert head_for(reg, folder, parse_options('{"head_motion": false}')) is None
    assert head_for(reg, folder, parse_options(None)) == head
    # a parent scaled in the pose (the neck at 2x): the head's size doubles in armature space, and so does a
    # unit of its location: the range, in location units, stays (it was 2x, 4x the motion in the world)
    scaled = dataclasses.replace(model, bone_basis=model.bone_basis.copy())
    scaled.bone_basis[model.bone_index("neck"), :3, :3] *= 2.0
    scaled.save(copy)
    np.testing.assert_allclose(head_row(reg, copy).hi[:2], head.hi[:2], rtol=1e-6)
    # a connected head bone: Blender ignores its location, so the row's location is locked
    connected = Registration.model_validate({**reg.model_dump(), "head_channels": {"use_connect": True,
                                                                                   "use_local_location": True}})
    locked = head_row(connected, folder)
    assert locked.lo[:3] == locked.hi[:3] == (0.0, 0.0, 0.0) and locked.hi[3:] == head.hi[3:]
    assert not ControlSpace(connected, head=locked).free[-1, :3].any()


@pytest.mark.parametrize("name", ["sample", "kaiju", "godette"])
def test_torch_model_with_a_head_row_matches_the_reference(name, registered):
    folder = registered(name)
    reg = Registration.load(folder)
    model = RigModel.load(folder)
    space = ControlSpace(reg, key_neutral=key_neutrals(folder), head=head_row(reg, folder))
    assert space.head_row == space.n_bones - 1
    trm = TorchRigModel(model, space)
    u = np.random.default_rng(5).uniform(0, 1, (3, *space.shape))
    with torch.no_grad():
        got = trm(torch.as_tensor(u)).numpy()
        neutral = trm(torch.as_tensor(space.neutral()[None])).numpy()[0]
        head_only = space.neutral()
        head_only[space.head_row, 3] = 0.7  # +7 degrees about the head's local X
        turned = trm(torch.as_tensor(head_only[None])).numpy()[0]
    np.testing.assert_allclose(neutral, np.concatenate(evaluate(model)), atol=1e-9)
    for i in range(len(u)):
        np.testing.assert_allclose(got[i], reference(model, space, u[i]), atol=1e-9)
    assert np.abs(turned - neutral).max() > 1e-3  # the head row moves the head


@pytest.mark.parametrize("name", ["sample", "kaiju"])
def test_torch_model_with_a_head_row_matches_blender(name, registered, tmp_path):
    """Random poses (head included) through ControlSpace.to_pose, evaluated by Blender and by the torch model."""
    folder = registered(name)
    reg = Registration.load(folder)
    space = ControlSpace(reg, head=head_row(reg, folder))
    u = np.random.default_rng(12).uniform(0, 1, (3, *space.shape))
    assert all(reg.head_bone in space.to_pose(x).bones for x in u)
    err = torch_vs_blender(folder, space, u, tmp_path)
    assert err < 1e-6, f"{name}: torch rig model with a head row differs from Blender by {err:.3g} m"


@needs_bpy
def test_default_fit_recovers_a_turned_head(registered):
    from rigfit_trainer.pipeline import fit_frames
    from rigfit_trainer.local_pool import LocalPool
    from trainer_helpers import jaw_open_gt

    folder = registered("sample")
    reg = Registration.load(folder)
    space = ControlSpace(reg, head=head_row(reg, folder))
    h = space.head_row
    gt = jaw_open_gt(reg, space)
    gt[h, 4] = 0.5 + 10 / (2 * HEAD_ROTATION_DEG)  # the head turned 10 degrees about its local Y (up)
    want = space.to_pose(gt).bones
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        (target,) = pool.render(pool.add_rig(folder), space.to_poses([gt]))
        doc = fit_frames(folder, [("turned.png", target)], parse_options(None), pool).animation
        face_only = fit_frames(folder, [("turned.png", target)],
                               parse_options({"head_motion": False, "budget": {"renders": 20}}), pool).animation
    f = doc["frames"][0]
    assert doc["method"] == "flow" and f["flags"] == [], f
    head_err = _angle(f["bones"]["head"]["rotation_quaternion"], want["head"].rotation_quaternion)
    jaw_err = _angle(f["bones"]["jaw"]["rotation_quaternion"], want["jaw"].rotation_quaternion)
    print(f"turned head + open jaw: head rotation error {head_err:.2f} deg, jaw {jaw_err:.2f} deg")
    assert head_err < 2.0 and jaw_err < 6.0
    assert "head" not in face_only["frames"][0]["bones"]


@needs_bpy
def test_a_shifted_neutral_frame_moves_neither_the_face_nor_the_head(registered):
    """The sample rig is a bust: no static vertex holds the frame. A damaged neutral frame shifted by (2, -3) px
    must come back neutral (the shift is the frame's similarity), not as a turned head or an opened jaw, for
    every noise seed tried (one seed alone was a coin toss before the frame's shift was held)."""
    import cv2

    from rigfit_trainer.methods.base import RegContext
    from rigfit_trainer.pipeline import build_method

    folder = registered("sample")
    with neutral_scene(folder) as (reg, space, render, neutral, drift_of):
        h, w = neutral.shape[:2]
        shifted = cv2.warpAffine(neutral, np.float32([[1, 0, 2], [0, 1, -3]]), (w, h), borderMode=cv2.BORDER_REPLICATE)
        for seed in range(4):
            noisy = np.clip(shifted + np.random.default_rng(seed).normal(0, 3, shifted.shape), 0, 255).astype(np.uint8)
            method = build_method("flow", {}, RegContext.load(folder, reg))
            drift = drift_of(method.fit(noisy, space, render, Budget(renders=40)).u)
            print(f"seed {seed}: drift {drift.mean():.3f} px (max {drift.max():.2f}), similarity {method.similarity}")
            assert drift.mean() < 0.3, (seed, drift.mean())
            assert np.allclose(method.similarity[:2], (2, -3), atol=0.5), (seed, method.similarity)
