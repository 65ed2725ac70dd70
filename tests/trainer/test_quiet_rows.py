"""Controls moved too little to be the face's (flow_frame.quiet_rows, flow option `control_min_px`): a row whose
move from neutral shifts no solve vertex by `control_min_px` is held at neutral and the solve made again, from
a cold start and from a warm one. A brow raise of the face alone was fitted with the eyes, lids and head moved by a fraction
of a pixel each, which over the whole face added more error than the brows' own."""

from __future__ import annotations

import importlib.util
import numpy as np
import pytest

from rigfit_trainer.methods.flow_frame import hold_quiet, quiet_rows
from trainer_helpers import fit_ratio, neutral_scene

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


def _space():
    """3 rows of one free axis each, 3 points: row 0 moves them along x by 5 px per unit, row 1 along y by 20 px,
    row 2 along x by 1 px -> (free (3, 6), Jacobian (3, 2, 3))."""
    free = np.zeros((3, 6), bool)
    free[:, 0] = True
    jac = np.zeros((3, 2, 3))
    jac[:, 0, 0], jac[:, 1, 1], jac[:, 0, 2] = 5.0, 20.0, 1.0
    return free, jac


def test_rows_whose_own_move_is_below_the_threshold_are_quiet():
    free, jac = _space()
    rest, new = np.zeros((3, 6)), np.zeros((3, 6))
    new[0, 0], new[1, 0], new[2, 0] = 0.3, 0.01, 0.2  # 1.5 px, 0.2 px, 0.2 px
    assert quiet_rows(free, rest, new, jac, 0.5) == [1, 2]
    assert quiet_rows(free, rest, new, jac, 0.1) == []
    new[1, 0] = 0.0  # not moved: not listed
    assert quiet_rows(free, rest, new, jac, 0.5) == [2]
    assert quiet_rows(free, rest, rest, jac, 0.5) == []


def test_the_quiet_rows_are_held_until_none_is_left():
    free, jac = _space()
    rest, new = np.zeros((3, 6)), np.zeros((3, 6))
    new[0, 0], new[1, 0], new[2, 0] = 0.3, 0.01, 0.3  # row 1 quiet; row 2 (0.3 px) quiet too
    calls = []

    def solve(held):  # the rows held at rest, the others where the first solve put them
        calls.append(held)
        u = new.copy()
        u[list(held)] = 0.0
        return u, np.zeros(4)

    u, _ = hold_quiet(free, rest, (new, np.zeros(4)), lambda: jac, 0.5, solve)
    assert calls == [(1, 2)] and u[0, 0] == 0.3 and not u[1:].any()


@needs_bpy
def test_a_brow_raise_of_the_face_alone_moves_nothing_else(registered):
    folder = registered("sample")
    with neutral_scene(folder) as (reg, space, render, neutral, _):
        gt = space.neutral()
        brows = [n for n in space.names if n.startswith("brow_")]
        for name in brows:  # every brow control raised, the head and the rest of the face at rest
            gt[space.names.index(name), 2] -= 0.4
        fit = fit_ratio(folder, reg, space, render, gt)
        now, u = fit({})
        before, _ = fit({"control_min_px": 0})
        others = [i for i, n in enumerate(space.names) if n not in brows]
        print(f"brow raise, the face alone: ratio {before:.3f} without the rule, {now:.3f} with it")
        assert now < 0.5 * before, (now, before)
        assert np.abs(u[others] - space.neutral()[others]).max() < 1e-6  # nothing but the brows moved

        # a warm start (a video's next frame): the brows part of the way, an eye turned by a hair
        init = space.neutral() + 0.75 * (gt - space.neutral())
        eye = next(i for i, n in enumerate(space.names) if n.startswith("eye"))
        init[eye, np.flatnonzero(space.free[eye])[0]] += 0.003
        _, warm = fit({}, init=init)
        print("warm start: the eye row", warm[eye], "neutral", space.neutral()[eye])
        assert np.abs(warm[others] - space.neutral()[others]).max() < 1e-6  # held at neutral, not at the start
