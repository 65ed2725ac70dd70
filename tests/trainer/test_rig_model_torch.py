"""TorchRigModel: matches the numpy reference (rigfit_proto.rig_model.evaluate) and Blender, differentiably."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import run_python
from rigfit_proto.registration import Registration
from rigfit_proto.rig_model import RigModel, evaluate
from rigfit_trainer.params import ControlSpace
from rigfit_trainer.rig_model import TorchRigModel


def _quat_matrix(q):
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def reference(model: RigModel, space: ControlSpace, u: np.ndarray, keys: dict | None = None) -> np.ndarray:
    """numpy: ControlSpace.to_pose -> matrix_basis T R S (neutral scale) -> rig_model.evaluate."""
    basis = {}
    for name, ch in space.to_pose(u).bones.items():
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
    return folder, reg, RigModel.load(folder), ControlSpace(reg)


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
    if model.shape_keys:  # shape keys beside the bones
        vals = rng.uniform(0, 1, (1, len(model.shape_keys)))
        with torch.no_grad():
            got = trm(torch.as_tensor(u[:1]), torch.as_tensor(vals)).numpy()[0]
        want = reference(model, space, u[0], dict(zip(model.shape_keys, vals[0])))
        np.testing.assert_allclose(got, want, atol=1e-9)
        assert np.abs(got - trm(torch.as_tensor(u[:1])).detach().numpy()[0]).max() > 1e-4  # the keys move vertices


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
    model, space = RigModel.load(folder), ControlSpace(reg)
    u = np.random.default_rng(11).uniform(0, 1, (3, *space.shape))
    poses = [space.to_pose(x).model_dump(exclude_none=True) for x in u]
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    out = tmp_path / "v.npz"
    run_python(["-m", "rigfit_renderer.metric", folder, tmp_path / "poses.json", out, "--all"], timeout=300)
    with np.load(out) as z:
        blender = z["all_vertices"]
    with torch.no_grad():
        got = TorchRigModel(model, space)(torch.as_tensor(u)).numpy()
    err = np.linalg.norm(got - blender, axis=-1).max()
    assert err < 1e-6, f"{name}: torch rig model differs from Blender by {err:.3g} m"
