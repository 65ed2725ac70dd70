"""rig_model.npz: save/load round trip, refusal of pickles and incomplete files, the numpy evaluator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rigfit_proto.rig_model import FILENAME, RigModel, RigModelError, evaluate, pose_matrices


def _translate(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _rot_z(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def tiny_model() -> RigModel:
    """Two bones (Root at the origin, Jaw at z=1 below it), one 3-vertex mesh offset by +x in world, one key."""
    rest = np.stack([np.eye(4), _translate(0, 0, 1)])
    mesh_world = _translate(1, 0, 0)[None]
    return RigModel(
        bone_names=np.array(["Root", "Jaw"]), bone_parent=np.array([-1, 0]), bone_rest=rest,
        bone_basis=np.stack([np.eye(4), np.eye(4)]), bone_pose=rest.copy(), bone_fixed=np.array([False, False]),
        armature_world=np.eye(4), mesh_names=np.array(["Face"]), mesh_world=mesh_world,
        mesh_offsets=np.array([0, 3]), rest_co=np.array([[0.0, 0, 0], [0, 0, 1], [0, 1, 1]]),
        weight_index=np.array([[0, 0], [1, 0], [0, 1]]), weight_value=np.array([[0.0, 0], [1, 0], [0.5, 0.5]]),
        key_names=np.array(["Face/A"]), key_mesh=np.array([0]), key_neutral=np.array([0.0]),
        key_range=np.array([[0.0, 1.0]]), key_offsets=np.array([0, 1]), key_vertex=np.array([1]),
        key_delta=np.array([[0.0, 0.1, 0.0]]))


def test_round_trip(tmp_path):
    m = tiny_model()
    path = m.save(tmp_path)
    assert path.name == FILENAME
    back = RigModel.load(tmp_path)
    assert back.bones == ["Root", "Jaw"] and back.meshes == ["Face"] and back.shape_keys == ["Face/A"]
    for name in ("bone_parent", "bone_rest", "bone_basis", "bone_pose", "bone_fixed", "mesh_world", "rest_co",
                 "weight_index", "weight_value", "key_delta", "key_vertex", "key_offsets"):
        np.testing.assert_array_equal(getattr(back, name), getattr(m, name), err_msg=name)
    assert RigModel.load(path).bones == back.bones  # the file itself also loads


def test_evaluate_neutral_and_pose():
    m = tiny_model()
    world = evaluate(m)[0]
    # neutral: rest coordinates through the mesh's world matrix; the unweighted vertex 0 stays at rest too
    np.testing.assert_allclose(world, m.rest_co + [1, 0, 0], atol=1e-12)
    # the jaw (head at z=1) turns 90 degrees about z: armature-space (1, 0, 1) -> (0, 1, 1); vertex 2 at
    # (1, 1, 1) is half root (stays) and half jaw (-> (-1, 1, 1)): (0, 1, 1)
    world = evaluate(m, {"Jaw": _rot_z(90)})[0]
    np.testing.assert_allclose(world, [[1, 0, 0], [0, 1, 1], [0, 1, 1]], atol=1e-12)
    np.testing.assert_allclose(pose_matrices(m, {"Jaw": _rot_z(90)})[1], _translate(0, 0, 1) @ _rot_z(90), atol=1e-12)
    # the root carries the jaw: both turn
    world = evaluate(m, {"Root": _rot_z(90)})[0]
    np.testing.assert_allclose(world, [[1, 0, 0], [0, 1, 1], [-1, 1, 1]], atol=1e-12)  # vertex 0: unweighted
    # a shape key adds its delta scaled by (value - neutral), before skinning
    world = evaluate(m, None, {"Face/A": 0.5})[0]
    np.testing.assert_allclose(world[1], [1, 0.05, 1], atol=1e-12)
    with pytest.raises(KeyError):
        evaluate(m, {"Nope": np.eye(4)})


def test_refuses_pickles(tmp_path):
    arrays = {k: np.asarray(v) for k, v in vars(tiny_model()).items()}
    arrays["bone_names"] = np.array(["Root", "Jaw"], dtype=object)
    np.savez(tmp_path / FILENAME, format=np.array("rigfit.rig_model/1"), **arrays)
    with pytest.raises(RigModelError, match="pickle"):
        RigModel.load(tmp_path)


def test_refuses_missing_arrays_and_files(tmp_path):
    arrays = {k: np.asarray(v) for k, v in vars(tiny_model()).items() if k != "weight_value"}
    np.savez(tmp_path / FILENAME, format=np.array("rigfit.rig_model/1"), **arrays)
    with pytest.raises(RigModelError, match="weight_value"):
        RigModel.load(tmp_path)
    with pytest.raises(RigModelError, match="does not exist"):
        RigModel.load(tmp_path / "nowhere")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / FILENAME).write_bytes(b"not a zip")
    with pytest.raises(RigModelError, match="not a readable npz"):
        RigModel.load(tmp_path / "junk")


def test_refuses_wrong_format_and_bad_order(tmp_path):
    m = tiny_model()
    arrays = {k: np.asarray(v) for k, v in vars(m).items()}
    np.savez(tmp_path / FILENAME, format=np.array("something/9"), **arrays)
    with pytest.raises(RigModelError, match="format"):
        RigModel.load(tmp_path)
    m.bone_parent = np.array([1, -1])  # child before parent
    m.save(tmp_path)
    with pytest.raises(RigModelError, match="parents"):
        RigModel.load(tmp_path)
