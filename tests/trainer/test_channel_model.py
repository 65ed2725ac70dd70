"""The channel model of a control rig without Blender: the npz round trip and its refusals, the torch model
against the numpy reference (all rows and a subset, channels the model lacks move nothing, gradients reach
u), registration.json's rig_model keeps old documents byte-identical and reads the new fields, and the
default method and flow's setup accept a channel model."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
import torch

from rigfit_proto.channel_model import ChannelModel, ChannelModelError, fit_axis, sample_points
from rigfit_proto.job import resolve_method
from rigfit_proto.registration import HeldOutError, RigModelCheck
from rigfit_trainer.channel_model import TorchChannelModel


def fake_model(kind="quadratic", seed=0) -> ChannelModel:
    rng = np.random.default_rng(seed)
    v, rows = 10, np.array([1, 4, 5, 8])
    chans = [("jaw", 3), ("jaw", 0), ("lip", 1)]
    quad = rng.normal(size=(len(rows), 3, 3)).astype(np.float32) if kind == "quadratic" else np.zeros((4, 3, 3), np.float32)
    return ChannelModel(kind=kind, channel_row=np.array([c[0] for c in chans]), channel_axis=np.array([c[1] for c in chans]),
                        channel_range=np.array([[-20, 20], [-0.01, 0.01], [0, 0.02]], np.float64),
                        mesh_names=np.array(["Head"]), mesh_offsets=np.array([0, v]), neutral=rng.normal(size=(v, 3)),
                        rows=rows, linear=rng.normal(size=(len(rows), 3, 3)).astype(np.float32), quadratic=quad)


class Space:
    """A bones-only ControlSpace stand-in: rows jaw, lip, head (the head row the model lacks)."""

    names = ["jaw", "lip", "head"]
    lo = np.array([[-0.01, 0, 0, -20, 0, 0], [0, 0, 0, 0, 0, 0], [0, 0, 0, -35, -35, -35]], np.float64)
    hi = np.array([[0.01, 0, 0, 20, 0, 0], [0, 0.02, 0, 0, 0, 0], [0, 0, 0, 35, 35, 35]], np.float64)
    free = hi > lo

    def neutral(self):
        span = np.where(self.free, self.hi - self.lo, 1.0)
        return np.where(self.free, -self.lo / span, 0.5)


def test_npz_round_trip_and_refusals(tmp_path):
    m = fake_model()
    m.save(tmp_path)
    back = ChannelModel.load(tmp_path)
    assert back.kind == "quadratic" and back.channels == m.channels
    np.testing.assert_array_equal(back.linear, m.linear)
    with pytest.raises(ChannelModelError, match="does not exist"):
        ChannelModel.load(tmp_path / "nowhere")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ChannelModelError, match="not a readable npz"):
        ChannelModel.load(tmp_path / "bad.npz")
    m.rows = np.array([1, 2])
    with pytest.raises(ChannelModelError, match="coefficients"):
        m.validate()


def test_fit_axis_recovers_a_quadratic_and_sampling_avoids_zero():
    v0 = np.zeros((2, 3))
    a, b = np.full((2, 3), 0.3), np.full((2, 3), -0.7)
    samples = [(d, v0 + a * d + b * d * d) for d in (-2.0, 3.0)]
    fa, fb = fit_axis(v0, samples)
    np.testing.assert_allclose(fa, a)
    np.testing.assert_allclose(fb, b)
    assert sample_points(-1.0, 2.0) == [-1.0, 2.0]
    assert sample_points(0.0, 2.0) == [1.0, 2.0]


def test_torch_model_matches_the_reference_and_has_gradients():
    m, space = fake_model(), Space()
    tcm = TorchChannelModel(m, space)
    assert tcm.n_used == 3  # the head row's channels are not in the model
    rng = np.random.default_rng(1)
    u = np.where(space.free, rng.uniform(0, 1, (2, 3, 6)), space.neutral())
    got = tcm(torch.as_tensor(u)).numpy()
    for b in range(2):
        d = space.lo + u[b] * (space.hi - space.lo)
        want = m.evaluate({("jaw", 3): d[0, 3], ("jaw", 0): d[0, 0], ("lip", 1): d[1, 1]})
        np.testing.assert_allclose(got[b], want, atol=1e-9)
    rows = np.array([0, 4, 8, 9])
    np.testing.assert_allclose(tcm(torch.as_tensor(u), rows=rows).numpy(), got[:, rows], atol=1e-12)
    head_only = space.neutral()
    head_only[2, 3:] = 0.9
    np.testing.assert_allclose(tcm(torch.as_tensor(head_only)).numpy()[0], m.neutral, atol=1e-12)
    ut = torch.as_tensor(u, dtype=torch.float64).requires_grad_(True)
    tcm(ut).sum().backward()
    assert ut.grad[:, 0, 3].abs().min() > 0 and float(ut.grad[:, 2].abs().max()) == 0.0


def test_rig_model_check_keeps_old_documents_and_reads_the_new_fields():
    old = {"exact": True, "max_error": 1e-7, "tolerance": 1e-6, "reason": None}
    check = RigModelCheck.model_validate(old)
    assert json.loads(check.model_dump_json()) == old  # nothing added to a plain rig's registration.json
    assert check.fit_model == "lbs" and resolve_method(None, {"rig_model": old}) == "flow"
    new = RigModelCheck(exact=False, max_error=0.1, reason="constraints", kind="quadratic",
                        heldout_error=HeldOutError(poses=8, max_m=0.04, mean_m=0.002, max_face=0.14, mean_face=0.007))
    doc = json.loads(new.model_dump_json())
    assert doc["kind"] == "quadratic" and doc["heldout_error"]["poses"] == 8
    assert RigModelCheck.model_validate(doc).fit_model == "quadratic"
    assert resolve_method(None, {"rig_model": doc}) == "flow"
    assert resolve_method(None, {"rig_model": {**old, "exact": False}}) == "approximator"


def test_flow_setup_takes_the_channel_model(tmp_path, monkeypatch):
    from rigfit_trainer.methods import flow_setup

    fake_model().save(tmp_path)
    rm = RigModelCheck(exact=False, max_error=0.1, kind="quadratic")
    reg = types.SimpleNamespace(camera=types.SimpleNamespace(model_dump=lambda: {
        "type": "ORTHO", "matrix_world": np.eye(4).tolist(), "resolution": [64, 64], "ortho_scale": 4.0}),
        render=types.SimpleNamespace(background=(0.1, 0.1, 0.1)))
    ctx = types.SimpleNamespace(folder=tmp_path, rig_model=rm, registration=reg)
    s = flow_setup.setup_for(ctx, Space())
    assert s.kind == "quadratic" and isinstance(s.full, TorchChannelModel)
    assert set(s.face_rows(1e-9)) <= {1, 4, 5, 8}
    (tmp_path / "channel_model.npz").unlink()
    with pytest.raises(ValueError, match="channel_model.npz is missing"):
        flow_setup.setup_for(ctx, Space())


def test_keep_start_defaults_to_the_channel_value_only_on_a_channel_model():
    from rigfit_trainer.methods import flow

    lbs, channel = types.SimpleNamespace(kind="lbs"), types.SimpleNamespace(kind="quadratic")
    assert flow.Method()._keep_start_fraction(lbs) == 0.0
    assert flow.Method()._keep_start_fraction(channel) == flow.CHANNEL_KEEP_START > 0
    assert flow.Method(keep_start=0.0)._keep_start_fraction(channel) == 0.0  # given: as given
    assert flow.Method(keep_start=0.3)._keep_start_fraction(lbs) == 0.3


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def with_head(m: ChannelModel, seed=2) -> ChannelModel:
    rng = np.random.default_rng(seed)
    frame = _rot(0, 90) @ _rot(2, 30)  # the control's axes in the world (a Y-up bone in a Z-up scene, turned)
    m.head_bone = "head"
    m.head_matrix = np.eye(4)
    m.head_matrix[:3, :3], m.head_matrix[:3, 3] = 0.5 * frame, [0.1, -0.2, 1.5]  # scaled: only its rotation counts
    m.head_basis = np.eye(4)
    m.head_follow = rng.uniform(0, 1, m.n_vertices).astype(np.float32)
    m.head_follow[:3] = [0.0, 1.0, 0.5]
    return m


def test_the_head_control_turns_the_face_about_its_head_by_each_vertex_share(tmp_path):
    m, space = with_head(fake_model()), Space()
    space.head_row = 2
    tcm = TorchChannelModel(m, space)
    rng = np.random.default_rng(3)
    u = np.where(space.free, rng.uniform(0, 1, (2, 3, 6)), space.neutral())
    got = tcm(torch.as_tensor(u)).numpy()
    frame = m.head_matrix[:3, :3] / 0.5
    for b in range(2):
        d = space.lo + u[b] * (space.hi - space.lo)
        local = _rot(2, d[2, 5]) @ _rot(1, d[2, 4]) @ _rot(0, d[2, 3])  # Blender's Euler XYZ: R = Rz Ry Rx
        face = m.evaluate({("jaw", 3): d[0, 3], ("jaw", 0): d[0, 0], ("lip", 1): d[1, 1]})
        want = face + m.head_follow[:, None] * ((face - m.head_matrix[:3, 3]) @ (frame @ local @ frame.T - np.eye(3)).T)
        np.testing.assert_allclose(got[b], want, atol=1e-6)
        np.testing.assert_allclose(got[b, 0], face[0], atol=1e-12)  # follow 0: not turned
        np.testing.assert_allclose(m.evaluate({("jaw", 3): d[0, 3], ("jaw", 0): d[0, 0], ("lip", 1): d[1, 1]},
                                              head_rotation=frame @ local @ frame.T), want, atol=1e-9)
    np.testing.assert_allclose(tcm(torch.as_tensor(space.neutral())).numpy()[0], m.neutral, atol=1e-12)
    rows = np.array([0, 2, 4, 9])  # rows the channels never move turn with the head too
    np.testing.assert_allclose(tcm(torch.as_tensor(u), rows=rows).numpy(), got[:, rows], atol=1e-12)
    ut = torch.as_tensor(u, dtype=torch.float64).requires_grad_(True)
    tcm(ut).sum().backward()
    assert float(ut.grad[:, 2, 3:].abs().min()) > 0
    m.save(tmp_path)
    back = ChannelModel.load(tmp_path)
    assert back.head_bone == "head" and back.has_head
    np.testing.assert_array_equal(back.head_follow, m.head_follow)


def test_a_channel_model_without_head_arrays_still_loads(tmp_path):
    m = fake_model()
    arrays = {k: v for k, v in np.load(m.save(tmp_path)).items() if not k.startswith("head_")}
    np.savez(tmp_path / "old.npz", **arrays)
    old = ChannelModel.load(tmp_path / "old.npz")
    assert not old.has_head and old.head_follow.shape == (0,)
    space = Space()
    space.head_row = 2
    u = space.neutral()
    u[2, 3:] = 0.9  # a head row the model has no control for moves nothing
    np.testing.assert_allclose(TorchChannelModel(old, space)(torch.as_tensor(u)).numpy()[0], old.neutral, atol=1e-12)
