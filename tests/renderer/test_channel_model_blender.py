"""The channel model of the generated Rigify rig in real Blender: registration records its kind and held-out
error; the model reproduces Blender's evaluated mesh at neutral and (quadratic kind) at the sampled deltas,
and its error on other random poses is of the size registration reported; plain rigs get none."""

from __future__ import annotations

import json

from conftest import REPO, run_python
from rigfit_proto.registration import Registration

SCRIPT = REPO / "tests" / "renderer" / "channel_model_script.py"


def test_rigify_registers_a_channel_model_that_matches_blender(registered):
    folder = registered("rigify")
    reg = Registration.load(folder)
    rm = reg.rig_model
    assert not rm.exact and rm.kind in ("linear", "quadratic") and rm.fit_model == rm.kind
    err = rm.heldout_error
    assert err.poses >= 4 and 0 < err.mean_m <= err.max_m and err.mean_face < 0.05
    assert abs(err.max_face - err.max_m / reg.model_extra["face_height"]) < 1e-9
    assert (folder / "channel_model.npz").is_file()
    assert any("channel model" in w for w in reg.warnings)
    proc = run_python([SCRIPT, folder], timeout=300)
    got = json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))[len("RESULT "):])
    face = reg.model_extra["face_height"]
    assert got["kind"] == rm.kind and got["channels"] > 0 and got["rows"] > 0
    assert got["neutral"] < 1e-6 * face
    if got["kind"] == "quadratic":  # through neutral and both sample deltas of every channel
        assert got["sampled"] < 1e-4 * face, got
    assert got["heldout_mean"] < 4 * err.mean_m and got["heldout_max"] < 4 * err.max_m, (got, err)


def test_plain_rigs_have_no_channel_model(registered):
    folder = registered("sample")
    doc = json.loads((folder / "registration.json").read_text())
    assert doc["rig_model"]["exact"] and set(doc["rig_model"]) == {"exact", "max_error", "tolerance", "reason"}
    assert not (folder / "channel_model.npz").exists()
