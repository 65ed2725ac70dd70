"""The amortised start (rigfit_trainer.start_encoder).

(a) No rendering (an untrained net written by start_encoder.write into a copy of the sample registration):
    load() reads it back; a stale file (another registration.json, a space of other controls) and a corrupt,
    foreign or hostile (pickled code) file give None, the last ones with a warning, and no code runs; the
    file is not part of the registration bundle.
(b) Real, the sample rig through LocalPool(workers=2): prepare() with 300 renders and 20 s of training writes
    a file that loads; predict() gives (C, 6) in [0, 1] with locked axes neutral, in milliseconds, and puts the
    jaw of a jaw-open target (trainer_helpers.jaw_open_gt) closer to the GT than neutral is.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import pickle
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from rigfit_proto.bundle import bundle_id
from rigfit_proto.registration import Registration
from rigfit_trainer import start_encoder
from rigfit_trainer.params import ControlSpace
from trainer_helpers import jaw_open_gt

torch.set_num_threads(1)
needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


@pytest.fixture
def reg_copy(registered, tmp_path) -> Path:
    """A private copy of the sample registration (a test may write into it)."""
    return Path(shutil.copytree(registered("sample"), tmp_path / "reg"))


class Canary:
    """Unpickling this touches a file: what a hostile start_encoder.pt would do with plain torch.load."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@needs_bpy
def test_load_refuses_stale_corrupt_and_hostile_files(reg_copy, tmp_path, caplog):
    space = ControlSpace(Registration.load(reg_copy))
    assert start_encoder.load(reg_copy, space) is None  # absent
    before = bundle_id(reg_copy)
    path = start_encoder.write(reg_copy, space, start_encoder.Net(space.dim), {"renders": 0})
    assert path == reg_copy / start_encoder.FILE and bundle_id(reg_copy) == before  # not part of the bundle
    enc = start_encoder.load(reg_copy, space)
    assert enc is not None and enc.predict(np.zeros((256, 256, 3), np.uint8)).shape == space.shape

    sub = ControlSpace(Registration.load(reg_copy), space.names[:2])  # other controls: stale
    assert start_encoder.load(reg_copy, sub) is None
    good = path.read_bytes()
    reg_json = (reg_copy / "registration.json").read_bytes()  # another registration: stale
    doc = json.loads(reg_json)
    (reg_copy / "registration.json").write_text(json.dumps({**doc, "warnings": doc.get("warnings", []) + ["x"]}))
    assert start_encoder.load(reg_copy, space) is None
    (reg_copy / "registration.json").write_bytes(reg_json)
    assert start_encoder.load(reg_copy, space) is not None

    marker = tmp_path / "pwned"
    bad = {"garbage": b"\x00not a torch file",
           "truncated": good[:len(good) // 2],
           "foreign": None,  # a valid torch file of the wrong format
           "shape": None,  # the right format, weights of another shape
           "hostile": pickle.dumps({"format": start_encoder.FORMAT, "x": Canary(marker)}, protocol=2)}
    for what, blob in bad.items():
        if what == "foreign":
            torch.save({"format": "something/1", "state_dict": {}}, path)
        elif what == "shape":
            path.write_bytes(good)
            d = torch.load(path, weights_only=True)
            d["state_dict"] = start_encoder.Net(space.dim + 1).state_dict()
            torch.save(d, path)
        else:
            path.write_bytes(blob)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="rigfit.start_encoder"):
            assert start_encoder.load(reg_copy, space) is None, what
        assert any("unreadable" in r.getMessage() for r in caplog.records), what
    assert not marker.exists()  # the hostile pickle never ran


@needs_bpy
def test_prepare_then_predict_jaw_open(reg_copy):
    from rigfit_trainer.local_pool import LocalPool

    reg = Registration.load(reg_copy)
    space = ControlSpace(reg)
    gt = jaw_open_gt(reg, space)
    with LocalPool(workers=2) as local, local.client(timeout_s=60) as pool:
        rig = pool.add_rig(reg_copy)

        def render(us):  # one list over both workers
            poses = space.to_poses(us)
            h = -(-len(poses) // 2)
            return [img for b in pool.render_batches(rig, [poses[:h], poses[h:]] if len(poses) > 1 else [poses])
                    for img in b]

        enc = start_encoder.prepare(reg_copy, space, render, renders=300, seconds=20, seed=0)
        (target,) = render([gt])
    assert enc.meta["renders"] == 300 and enc.meta["steps"] > 0
    loaded = start_encoder.load(reg_copy, space)
    assert loaded is not None and loaded.meta["renders"] == 300
    loaded.predict(target)
    t0 = time.perf_counter()
    u = loaded.predict(target)
    ms = (time.perf_counter() - t0) * 1000
    assert ms < 200, ms  # milliseconds (a few on one thread), not seconds
    assert u.shape == space.shape and np.all((u >= 0) & (u <= 1))
    assert np.array_equal(u[~space.free], space.neutral()[~space.free])
    np.testing.assert_allclose(u, enc.predict(target), atol=1e-6)  # the file holds the trained net
    j = space.names.index("jaw")
    d_pred, d_neutral = np.linalg.norm(u[j] - gt[j]), np.linalg.norm(space.neutral()[j] - gt[j])
    assert d_pred < d_neutral, (d_pred, d_neutral, u[j], gt[j])
