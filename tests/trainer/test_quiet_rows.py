"""Controls moved too little to be the face's (flow_frame.quiet_rows, flow option `control_min_px`): a row whose
move from neutral shifts no solve vertex by `control_min_px` is held at neutral and the solve made again, from
a cold start and from a warm one. A brow raise of the face alone was fitted with the eyes, lids and head moved by a fraction
of a pixel each, which over the whole face added more error than the brows' own."""

from __future__ import annotations

import importlib.util
import types

import numpy as np
import pytest

from rigfit_trainer.methods.flow_frame import quiet_rows
from trainer_helpers import neutral_scene

needs_bpy = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")


def _setup():
    """A stand-in FlowSetup: 3 points; row 0 moves them along x by 5 px per unit, row 1 along y by 20 px, row 2
    along x by 1 px."""
    def pixels(us, rows):
        base = np.stack([np.arange(3.0), np.zeros(3)], 1)[rows]
        return np.stack([base + np.stack([np.full(len(rows), 5.0 * u[0, 0] + 1.0 * u[2, 0]),
                                          np.full(len(rows), 20.0 * u[1, 0])], 1) for u in us])
    return types.SimpleNamespace(space=types.SimpleNamespace(head_row=None), pixels=pixels)


def test_rows_whose_own_move_is_below_the_threshold_are_quiet():
    start, new = np.zeros((3, 6)), np.zeros((3, 6))
    new[0, 0], new[1, 0], new[2, 0] = 0.3, 0.01, 0.2  # 1.5 px, 0.2 px, 0.2 px
    rows = np.arange(3)
    assert quiet_rows(_setup(), start, new, rows, 0.5) == [1, 2]
    assert quiet_rows(_setup(), start, new, rows, 0.1) == []
    new[1, 0] = 0.0  # not moved: not listed
    assert quiet_rows(_setup(), start, new, rows, 0.5) == [2]
    assert quiet_rows(_setup(), start, start, rows, 0.5) == []


@needs_bpy
def test_a_brow_raise_of_the_face_alone_moves_nothing_else(registered):
    from rigfit_trainer.methods.base import Budget, RegContext
    from rigfit_trainer.methods.flow_setup import setup_for
    from rigfit_trainer.pipeline import build_method

    folder = registered("sample")
    with neutral_scene(folder) as (reg, space, render, neutral, _):
        gt = space.neutral()
        brows = [n for n in space.names if n.startswith("brow_")]
        for name in brows:  # every brow control raised, the head and the rest of the face at rest
            gt[space.names.index(name), 2] -= 0.4
        (target,) = render([gt])
        s = setup_for(RegContext.load(folder, reg), space)
        rows = s.solve_rows(1e-4)
        at_gt = s.pixels(gt[None], rows)[0]
        away = np.linalg.norm(s.pixels(space.neutral()[None], rows)[0] - at_gt, axis=1).sum()

        def fit(options: dict) -> tuple[float, np.ndarray]:
            u = build_method("flow", options, RegContext.load(folder, reg)).fit(target, space, render,
                                                                                 Budget(renders=60)).u
            return float(np.linalg.norm(s.pixels(u[None], rows)[0] - at_gt, axis=1).sum() / away), u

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
        warm = build_method("flow", {}, RegContext.load(folder, reg)).fit(target, space, render, Budget(renders=60),
                                                                           init=init).u
        print("warm start: the eye row", warm[eye], "neutral", space.neutral()[eye])
        assert np.abs(warm[others] - space.neutral()[others]).max() < 1e-6  # held at neutral, not at the start
