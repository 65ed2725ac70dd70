"""`rigfit prepare REG_DIR`: trains the start encoder into the registration folder; `rigfit fit` then uses it.

A copy of the session's sample registration is prepared (others share that folder): a short budget (150
renders, 5 s of training), then the file loads for the fit's space and `start_point` offers its prediction.
"""

from __future__ import annotations

import importlib.util
import json
import shutil

import numpy as np
import pytest

from rigfit_proto.registration import Registration
from rigfit_trainer.fit import head_for, load_encoder, start_point
from rigfit_trainer.options import parse_options
from rigfit_trainer.params import ControlSpace
from test_fit_cli import rigfit

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


def test_prepare_needs_a_registration_folder(tmp_path):
    proc = rigfit("prepare", tmp_path, timeout=60)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a registration folder" in lines[0] and "rigfit register" in lines[0]


@needs_bpy
def test_prepare_writes_an_encoder_the_fit_uses(registered, tmp_path):
    folder = tmp_path / "reg"
    shutil.copytree(registered("sample"), folder)
    reg = Registration.load(folder)
    space = ControlSpace(reg, head=head_for(reg, folder, parse_options(None)))  # a default fit's space
    assert space.head_row is not None and load_encoder(folder, space) is None
    proc = rigfit("prepare", folder, "--renders", 150, "--seconds", 5, "--workers", 1, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["renders"] == 150 and summary["seconds_train"] > 0 and (folder / "start_encoder.pt").is_file()
    enc = load_encoder(folder, space)
    assert enc is not None
    assert load_encoder(folder, ControlSpace(reg)) is None  # another space (no head row): stale, not used
    target = np.zeros((256, 256, 3), np.uint8)
    u = enc.predict(target)
    assert u.shape == space.shape and (u >= 0).all() and (u <= 1).all()
    # start_point renders the candidate once and keeps it only if it beats neutral
    seen = []

    def render(us):
        seen.extend(us)
        return [np.full((256, 256, 3), 255, np.uint8) for _ in us]

    start = start_point(space, render, target, None, np.zeros_like(target), enc)
    assert len(seen) == 1 and np.array_equal(seen[0], u)
    assert np.array_equal(start, space.neutral())  # its (white) render is worse than the (black = target) neutral
