"""A head step too small to be the head's (flow_frame.head_is_noise): the solve is made again with the head and
the frame's similarity held. On a sharp frame of the face alone the joint solve moved the head by a fraction of
a pixel, every such candidate lost to the start by pixel loss, and the fit came back neutral."""

from __future__ import annotations

import importlib.util
import types

import numpy as np
import pytest

from rigfit_trainer.methods.flow_frame import head_is_noise
from trainer_helpers import fit_ratio, neutral_scene

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


def _setup(px_per_u: float):
    """A stand-in FlowSetup: 3 points; the face row 0 moves them along x, the head row 1 moves them along y."""
    def pixels(us, rows):
        base = np.stack([np.arange(3.0), np.zeros(3)], 1)[rows]
        return np.stack([base + np.stack([np.full(len(rows), 5.0 * u[0, 0]),
                                          np.full(len(rows), px_per_u * u[1, 0])], 1) for u in us])
    return types.SimpleNamespace(space=types.SimpleNamespace(head_row=1), pixels=pixels)


def test_a_head_step_below_the_threshold_is_noise():
    cur, new = np.zeros((2, 6)), np.zeros((2, 6))
    new[0, 0], new[1, 0] = 0.3, 0.01
    rows = np.arange(3)
    assert head_is_noise(_setup(20.0), cur, new, rows, 0.5)  # the head moves the points 0.2 px
    assert not head_is_noise(_setup(80.0), cur, new, rows, 0.5)  # 0.8 px: the head's
    new[1, 0] = 0.0
    assert not head_is_noise(_setup(20.0), cur, new, rows, 0.5)  # no head step at all


@needs_bpy
def test_a_smile_without_head_motion_is_fitted_with_the_head_row(registered, monkeypatch):
    from rigfit_trainer.methods import flow

    folder = registered("sample")
    with neutral_scene(folder) as (reg, space, render, neutral, _):
        gt = space.neutral()
        for side in ("lip_corner.L", "lip_corner.R"):  # the corners pulled: a smile, the head at rest
            gt[space.names.index(side), 2] -= 0.25
        fit = fit_ratio(folder, reg, space, render, gt)
        now = fit({})[0]  # with the head rule and the rule for quiet rows (test_quiet_rows.py), the head among them
        alone = fit({"control_min_px": 0})[0]
        monkeypatch.setattr(flow, "head_is_noise", lambda *a: False)
        before = fit({"control_min_px": 0})[0]
        print(f"smile without head motion: ratio {before:.3f} without the rule, {alone:.3f} with it, {now:.3f} with "
              "the quiet rows too")
        assert alone < 0.6 and alone < before - 0.2, (alone, before)
        assert now <= alone + 0.02, (now, alone)
