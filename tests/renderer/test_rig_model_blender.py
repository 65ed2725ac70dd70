"""The rig model exported at registration (rig_model.npz) against Blender: registration.json `rig_model`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import REPO, run_python
from rigfit_proto.registration import Registration
from rigfit_proto.rig_model import RigModel, evaluate


@pytest.mark.parametrize("name", ["sample", "kaiju"])
def test_exact_on_bone_rigs(name, registered):
    folder = registered(name)
    reg = Registration.load(folder)
    assert reg.rig_model is not None
    assert reg.rig_model.exact, reg.rig_model.reason
    assert reg.rig_model.max_error < 1e-6
    assert reg.rig_model.reason is None
    model = RigModel.load(folder)
    assert model.meshes == list(reg.skinned_meshes)
    for c in reg.facial_controls:
        model.bone_index(c.name)
    # the neutral model is the rest data through the neutral pose: not the rest pose itself
    assert np.isfinite(np.concatenate(evaluate(model))).all()


def test_godette_shape_keys(registered):
    folder = registered("godette")
    reg = Registration.load(folder)
    model = RigModel.load(folder)
    assert reg.shape_keys, "godette lists shape keys"
    assert set(model.shape_keys) == {f"{k.mesh}/{k.name}" for k in reg.shape_keys}
    # measured at registration: exact (2.6e-7 m) with random shape-key values beside random bone poses
    assert reg.rig_model.exact, reg.rig_model.reason
    assert reg.rig_model.max_error < 1e-6
    neutral = np.concatenate(evaluate(model))
    opened = np.concatenate(evaluate(model, None, {k: 1.0 for k in model.shape_keys}))
    assert np.abs(opened - neutral).max() > 1e-3  # the keys are in the model and move vertices


def test_rigify_control_rig_is_not_exact(registered):
    reg = Registration.load(registered("rigify"))
    assert reg.rig_model is not None and not reg.rig_model.exact
    assert "constraints" in reg.rig_model.reason and "drivers" in reg.rig_model.reason
    assert reg.rig_model.max_error > 1e-4
    assert any("rig model not exact" in w for w in reg.warnings)


def test_blender_rules_and_unsupported_features():
    """A synthetic rig: Blender's weight normalisation (a total <= 1e-4 stays at rest, non-deform and bone-less
    groups ignored), object transforms and a masked shape key reproduced; unsupported features detected."""
    proc = run_python([REPO / "tests" / "renderer" / "rig_model_synthetic_script.py"], timeout=300)
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    out = json.loads(line[len("RESULT "):])
    plain = out["plain"]
    assert plain["reasons"] == [] and plain["max_error"] < 1e-6, plain
    assert plain["weights_row_sums"][:6] == [0.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    for case, word in (("preserve_volume", "preserve volume"), ("constraint", "COPY_ROTATION"),
                       ("other_modifier", "DISPLACE")):
        assert any(word in r for r in out[case]["reasons"]), out[case]
        assert out[case]["max_error"] > 1e-4  # and the random poses show it
