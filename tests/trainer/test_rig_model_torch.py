"""TorchRigModel: matches the numpy reference (rigfit_proto.rig_model.evaluate) and Blender, differentiably;
shape-key rows of u (godette) drive the model's keys as an explicit shape_keys argument does."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from rigfit_proto.registration import Registration
from rigfit_proto.rig_model import RigModel, evaluate
from rigfit_trainer.params import ControlSpace, key_neutrals
from rigfit_trainer.rig_model import TorchRigModel
from trainer_helpers import torch_vs_blender


def _quat_matrix(q):
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def reference(model: RigModel, space: ControlSpace, u: np.ndarray, keys: dict | None = None) -> np.ndarray:
    """numpy: ControlSpace.to_pose -> matrix_basis T R S (neutral scale) -> rig_model.evaluate; the pose's
    shape-key values (the space's key rows) unless `keys` is given."""
    basis = {}
    pose = space.to_pose(u)
    keys = pose.shape_keys if keys is None else keys
    for name, ch in pose.bones.items():
        scale = np.linalg.norm(model.bone_basis[model.bone_index(name)][:3, :3], axis=0)
        m = np.eye(4)
        m[:3, :3] = _quat_matrix(ch.rotation_quaternion) * scale
        m[:3, 3] = ch.location
        basis[name] = m
    return np.concatenate(evaluate(model, basis, keys))


@pytest.fixture(scope="module", params=["sample", "godette"])
def rig(request, registered):
    folder = registered(request.param)
    reg = Registration.load(folder)
    return folder, reg, RigModel.load(folder), ControlSpace(reg, key_neutral=key_neutrals(folder))


def test_matches_numpy_reference(rig):
    _, reg, model, space = rig
    trm = TorchRigModel(model, space)
    rng = np.random.default_rng(3)
    u = rng.uniform(0, 1, (4, *space.shape))
    with torch.no_grad():
        got = trm(torch.as_tensor(u)).numpy()
        neutral = trm(torch.as_tensor(space.neutral()[None])).numpy()[0]
    np.testing.assert_allclose(neutral, np.concatenate(evaluate(model)), atol=1e-9)
    for i in range(len(u)):
        np.testing.assert_allclose(got[i], reference(model, space, u[i]), atol=1e-9)
    if model.shape_keys:  # an explicit shape_keys argument replaces the key rows' values
        vals = rng.uniform(0, 1, (1, len(model.shape_keys)))
        with torch.no_grad():
            got = trm(torch.as_tensor(u[:1]), torch.as_tensor(vals)).numpy()[0]
        want = reference(model, space, u[0], dict(zip(model.shape_keys, vals[0])))
        np.testing.assert_allclose(got, want, atol=1e-9)
        assert np.abs(got - trm(torch.as_tensor(u[:1])).detach().numpy()[0]).max() > 1e-4  # the keys move vertices


def test_key_rows_equal_the_explicit_shape_keys(rig):
    """u's key rows give the same mesh as a bones-only space with the same values passed as shape_keys, mapped
    by name (a subset of keys in the space: the others stay neutral); a key the model lacks is refused."""
    _, reg, model, space = rig
    if not space.key_names:
        pytest.skip("no shape keys")
    bones_only = ControlSpace(reg, shape_keys=False)
    rng = np.random.default_rng(8)
    u = rng.uniform(0, 1, (3, *space.shape))
    with torch.no_grad():
        got = TorchRigModel(model, space)(torch.as_tensor(u)).numpy()
        vals = np.stack([[dict(zip(space.key_names, space.key_values(x)))[k] for k in model.shape_keys] for x in u])
        want = TorchRigModel(model, bones_only)(torch.as_tensor(u[:, :space.n_bones]), torch.as_tensor(vals)).numpy()
        np.testing.assert_allclose(got, want, atol=1e-12)
        some = ControlSpace(reg, [space.bone_names[0], space.key_names[-1], space.key_names[1]],
                            key_neutral=key_neutrals(rig[0]))
        us = rng.uniform(0, 1, (2, *some.shape))
        got = TorchRigModel(model, some)(torch.as_tensor(us)).numpy()
        for i in range(len(us)):
            np.testing.assert_allclose(got[i], reference(model, some, us[i]), atol=1e-9)
        assert np.abs(got[0] - got[1]).max() > 1e-4
    lacking = dataclasses.replace(model, key_names=np.array([k + "x" for k in model.shape_keys]))
    with pytest.raises(ValueError, match=f"no shape key {space.key_names[0]}"):
        TorchRigModel(lacking, space)
    TorchRigModel(lacking, bones_only)  # a bones-only space needs no key of the model


def test_gradients_flow(rig):
    _, reg, model, space = rig
    trm = TorchRigModel(model, space)
    u = torch.as_tensor(np.clip(space.neutral() + 0.1, 0.05, 0.95)[None], dtype=torch.float64).requires_grad_(True)
    world = trm(u)
    px = trm.project(world, reg.camera.model_dump())
    (px.square().sum() + world.square().sum()).backward()
    g = u.grad.numpy()[0]
    assert np.isfinite(g).all()
    free = space.free
    assert np.abs(g[free]).max() > 0
    c = space.names.index(reg.facial_controls[0].name)
    assert np.abs(g[c][free[c]]).max() > 0, "the first control moves vertices but got no gradient"
    moving_keys = [space.n_bones + k for k, name in enumerate(space.key_names)
                   if model.key_offsets[model.shape_keys.index(name) + 1] > model.key_offsets[model.shape_keys.index(name)]]
    assert all(np.abs(g[r, 0]) > 0 for r in moving_keys), "a shape-key row got no gradient"


def test_project_matches_metric(rig):
    from rigfit_renderer.metric import project

    _, reg, model, space = rig
    trm = TorchRigModel(model, space, camera=reg.camera.model_dump())
    with torch.no_grad():
        world = trm(torch.as_tensor(space.neutral()[None]))
        px = trm.project(world).numpy()[0]
    np.testing.assert_allclose(px, project(world.numpy()[0], reg.camera.model_dump()), atol=1e-9)
    cam = dict(reg.camera.model_dump(), type="PERSP", lens_mm=50.0, sensor_width_mm=36.0)
    cam["matrix_world"] = [[1, 0, 0, 0], [0, 0, -1, -3], [0, 1, 0, 1.5], [0, 0, 0, 1]]
    np.testing.assert_allclose(trm.project(world, cam).numpy()[0], project(world.numpy()[0], cam), atol=1e-9)


@pytest.mark.parametrize("name", ["sample", "kaiju"])
def test_matches_blender(name, registered, tmp_path):
    """Poses through ControlSpace.to_pose, evaluated by Blender (metric CLI) and by the torch model."""
    folder = registered(name)
    reg = Registration.load(folder)
    space = ControlSpace(reg)
    u = np.random.default_rng(11).uniform(0, 1, (3, *space.shape))
    err = torch_vs_blender(folder, space, u, tmp_path)
    assert err < 1e-6, f"{name}: torch rig model differs from Blender by {err:.3g} m"
