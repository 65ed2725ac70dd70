"""ControlSpace: unit parameters <-> absolute channels, both ways (the warm start of a trainer reads poses back);
shape-key rows after the bone rows (values 0..1 beside the bones, for hybrid rigs)."""

import numpy as np
import pytest

from rigfit_proto.pose import Pose
from rigfit_proto.registration import Registration
from rigfit_trainer.params import ControlSpace, euler_xyz_to_quat, key_neutrals, quat_to_euler_xyz


def test_euler_quaternion_round_trip():
    rng = np.random.default_rng(3)
    deg = rng.uniform(-80, 80, size=(200, 3))
    np.testing.assert_allclose(quat_to_euler_xyz(euler_xyz_to_quat(deg)), deg, atol=1e-9)


def test_from_pose_inverts_to_pose(registered):
    space = ControlSpace(Registration.load(registered("sample")))
    rng = np.random.default_rng(7)
    for expressiveness in (1.0, 0.5):
        u = np.where(space.free, rng.uniform(0, 1, space.shape), space.neutral())
        pose = space.to_pose(u, expressiveness)
        bones = {b: ch.model_dump(exclude_none=True) for b, ch in pose.bones.items()}
        np.testing.assert_allclose(space.from_pose(bones, expressiveness), u, atol=1e-9)
    assert np.array_equal(space.from_pose({}), space.neutral())  # missing bones stay neutral


# -- shape-key rows (no Blender: a small registration with two controls and three keys) --------------------
def hybrid_registration(**extra_key) -> Registration:
    """Controls 'a' (6 free) and 'b' (rotation X only); keys Face/A [0, 1], Face/B [-1, 1], Body/C [0, 0]."""
    def control(name, loc, rot):
        return {"name": name, "parent": "head", "weighted": True, "vertices": 10, "impact_map": f"impact/{name}.png",
                "search_space": {"location": loc, "rotation_euler_deg": rot},
                "neutral": {"location": [0.1, 0, 0], "rotation_quaternion": [1, 0, 0, 0]}}
    return Registration.model_validate({
        "rig": {"file": "fake.blend", "sha256": "0" * 64, "armature": "Armature"}, "head_bone": "head",
        "forward_axis": "-Y", "excluded_bones": [],
        "facial_controls": [control("a", [[-0.01, 0.01]] * 3, [[-20, 20]] * 3),
                            control("b", [[0, 0]] * 3, [[-5, 15], [0, 0], [0, 0]])],
        "shape_keys": [{"mesh": "Face", "name": "A", "range": [0, 1], **extra_key},
                       {"mesh": "Face", "name": "B", "range": [-1, 1]}, {"mesh": "Body", "name": "C", "range": [0, 0]}],
        "camera": {"type": "ORTHO", "matrix_world": np.eye(4).tolist(), "ortho_scale": 1.0, "clip": [0.1, 10],
                   "resolution": [32, 32]},
        "render": {"light": "STUDIO", "color_type": "MATERIAL", "background": [0, 0, 0]}})


def _frame(pose):
    return {b: ch.model_dump(exclude_none=True) for b, ch in pose.bones.items()}, dict(pose.shape_keys)


def test_key_rows_follow_the_bone_rows():
    reg = hybrid_registration()
    space = ControlSpace(reg)
    assert space.names == ["a", "b", "Face/A", "Face/B", "Body/C"] and space.shape == (5, 6)
    assert space.bone_names == ["a", "b"] and space.key_names == ["Face/A", "Face/B", "Body/C"] and space.n_bones == 2
    assert space.free[2:].tolist() == [[True] + [False] * 5] * 2 + [[False] * 6]  # Body/C: range [0, 0], locked
    assert space.dim == 6 + 1 + 2
    np.testing.assert_array_equal(space.lo[2:, 0], [0, -1, 0])
    np.testing.assert_array_equal(space.hi[2:, 0], [1, 1, 0])
    np.testing.assert_array_equal(space.u_neutral[2:4, 0], [0.0, 0.5])  # neutral value 0 (no rig model given)
    assert space.neutral_loc.shape == (2, 3) and space.neutral_rot.shape == (2, 4)
    pose = space.to_pose(space.neutral())
    assert set(pose.bones) == {"a", "b"} and pose.shape_keys == {"Face/A": 0.0, "Face/B": 0.0, "Body/C": 0.0}
    # the bone rows are those of a bones-only space, value for value
    bones_only = ControlSpace(reg, shape_keys=False)
    assert bones_only.names == ["a", "b"] and bones_only.key_names == [] and bones_only.n_bones == 2
    for attr in ("lo", "hi", "free", "u_neutral"):
        np.testing.assert_array_equal(getattr(space, attr)[:2], getattr(bones_only, attr))
    u = np.random.default_rng(1).uniform(0, 1, space.shape)
    assert space.to_pose(u).bones == bones_only.to_pose(u[:2]).bones
    assert bones_only.to_pose(u[:2]).shape_keys == {}


def test_key_rows_round_trip_through_poses():
    space = ControlSpace(hybrid_registration())
    rng = np.random.default_rng(5)
    u = np.where(space.free, rng.uniform(0, 1, space.shape), space.neutral())
    u[2, 0], u[3, 0] = 0.8, 0.25
    pose = space.to_pose(u)
    assert pose.shape_keys["Face/A"] == pytest.approx(0.8) and pose.shape_keys["Face/B"] == pytest.approx(-0.5)
    np.testing.assert_allclose(space.key_values(u), [0.8, -0.5, 0.0])
    for expressiveness in (1.0, 0.5):
        bones, keys = _frame(space.to_pose(u, expressiveness))
        np.testing.assert_allclose(space.from_pose(bones, expressiveness, keys), u, atol=1e-9)
    half = space.to_pose(u, 0.5).shape_keys
    assert half["Face/A"] == pytest.approx(0.4) and half["Face/B"] == pytest.approx(-0.25)  # deltas scale
    assert space.to_pose(u, 2.0).shape_keys["Face/A"] == 1.0  # 0 + 2 * 0.8, clipped to the range
    assert space.to_pose(u, 0.0).shape_keys == space.to_pose(space.neutral()).shape_keys
    bones, _ = _frame(pose)
    np.testing.assert_array_equal(space.from_pose(bones)[2:], space.neutral()[2:])  # keys missing: neutral
    np.testing.assert_array_equal(space.from_pose({}, 1.0, {"Face/B": 1.0})[3], [1, 0.5, 0.5, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(space.from_pose({}, 1.0, {"Face/A": 7.0})[2, 0], 1.0)  # clipped to [0, 1]


def test_key_neutral_values():
    reg = hybrid_registration()
    space = ControlSpace(reg, key_neutral={"Face/A": 0.25, "Face/Z": 1.0})  # a name the space lacks: unused
    np.testing.assert_array_equal(space.key_neutral, [0.25, 0.0, 0.0])
    assert space.lo[2, 0] == -0.25 and space.hi[2, 0] == 0.75 and space.u_neutral[2, 0] == 0.25
    assert space.to_pose(space.neutral()).shape_keys["Face/A"] == 0.25  # u_neutral is the neutral value
    u = space.neutral()
    u[2, 0] = 1.0
    assert space.to_pose(u).shape_keys["Face/A"] == 1.0 and space.to_pose(u, 0.5).shape_keys["Face/A"] == 0.625
    np.testing.assert_allclose(space.from_pose({}, 0.5, {"Face/A": 0.625}), u)
    # a registration whose key entry records its neutral value (an optional extension field)
    assert ControlSpace(hybrid_registration(neutral=0.5)).key_neutral[0] == 0.5
    assert ControlSpace(hybrid_registration(neutral=0.5), key_neutral={"Face/A": 0.1}).key_neutral[0] == 0.1


def test_bones_option_selects_bones_and_keys():
    reg = hybrid_registration()
    only_key = ControlSpace(reg, ["Face/B"])
    assert only_key.names == ["Face/B"] and only_key.n_bones == 0 and only_key.bone_names == []
    u = only_key.neutral()
    u[0, 0] = 1.0
    assert only_key.to_pose(u) == Pose(shape_keys={"Face/B": 1.0})
    mixed = ControlSpace(reg, ["Face/B", "b"])  # registration order: bones, then keys
    assert mixed.names == ["b", "Face/B"] and mixed.n_bones == 1 and mixed.key_names == ["Face/B"]
    assert ControlSpace(reg, ["a"]).key_names == []  # a bone list names no key: no key is fitted
    with pytest.raises(ValueError, match="Face/Nope"):
        ControlSpace(reg, ["a", "Face/Nope"])
    with pytest.raises(ValueError, match="shape_keys=False"):
        ControlSpace(reg, ["Face/A"], shape_keys=False)
    assert ControlSpace(reg, ["a", "b"], shape_keys=False).names == ["a", "b"]


def test_key_neutrals_reads_the_rig_model(tmp_path):
    assert key_neutrals(tmp_path) == {}  # no rig_model.npz
    np.savez(tmp_path / "rig_model.npz", key_names=np.array(["Face/A", "Face/B"]), key_neutral=np.array([0.25, 0.0]))
    assert key_neutrals(tmp_path) == {"Face/A": 0.25, "Face/B": 0.0}
