"""The frame's own motion in method flow (methods/flow_frame.py, FlowSetup.warp), on synthetic data: no Blender.

(a) A view moved by the similarity repeats the frame's edge where it uncovers pixels: a body cut by the frame's
    border goes on past it, as in a shifted deepfake frame (a background fill made an edge whose flow pulled the
    stabilisation's anchors: a sumerian_cristine damaged neutral frame drifted 1.04 px, docs/fitting.md).
(b) anchor_fit / stabilise: anchors in a band below the face (a collar) with flow noise give the shift alone,
    with no scale or rotation, when they agree on a shift; a real zoom or roll of the whole frame (1-3%) still
    gives the similarity.
(c) frame_shift: the median flow when most points agree on it, None when they spread (a turned head).
(d) Method._frame: on a bust the points' shift is the frame's (measured once).
"""

from __future__ import annotations

import numpy as np
import pytest

from rigfit_trainer.methods.flow import Method
from rigfit_trainer.methods.flow_frame import anchor_fit, frame_shift, stabilise
from rigfit_trainer.methods.flow_options import FlowOptions
from rigfit_trainer.methods.flow_setup import FlowSetup, apply_similarity

OPTS = FlowOptions()


def _setup(centre=(128.0, 110.0), scale_px=200.0) -> FlowSetup:
    s = object.__new__(FlowSetup)  # warp and stabilise read only these
    s.centre, s.scale_px = np.asarray(centre), scale_px
    return s


def test_a_shifted_view_repeats_the_frame_edge():
    img = np.zeros((64, 64, 3), np.uint8)
    img[40:, :] = (200, 150, 120)  # a body cut by the bottom border
    moved = _setup((32.0, 32.0)).warp(img, np.array([0.0, -3.0, 0.0, 0.0]))  # up by 3 px
    assert (moved[-3:] == (200, 150, 120)).all()  # the body goes on past the border, no background band
    assert (moved[37:] == (200, 150, 120)).all() and (moved[:37] == 0).all()


def _collar(n=300, seed=0):
    rng = np.random.default_rng(seed)
    q = np.stack([rng.uniform(40, 216, n), rng.uniform(210, 250, n)], 1)  # a band ~100 px below the centre
    return q, rng


def test_collar_anchors_give_the_frame_shift_alone():
    s = _setup()
    q, rng = _collar()
    shift = np.array([2.0, -3.0])
    goal = q + shift + rng.normal(0, 0.3, q.shape)  # flow noise, correlated along the band: no similarity
    goal[:, 0] += 0.004 * (q[:, 0] - 128.0)  # (a whole-frame scale would move y too)
    goal[:, 1] += 0.2 * np.sin(q[:, 0] / 20.0)
    mats = np.broadcast_to(np.eye(2), (len(q), 2, 2)).copy()
    fit = anchor_fit(s, np.zeros(4), (q, goal, mats), OPTS, shift_first=True)
    assert fit[2]  # a shift alone
    sim = stabilise(s, np.zeros(4), fit, OPTS)
    np.testing.assert_allclose(sim[:2], shift, atol=0.1)
    assert sim[2] == 0 and sim[3] == 0


@pytest.mark.parametrize("zoom, roll", [(0.01, 0.0), (0.02, 0.0), (0.03, 0.0), (0.0, 0.01)])
@pytest.mark.parametrize("aperture", [1.0, 0.5])
def test_a_zoom_or_roll_of_the_whole_frame_is_still_a_similarity(zoom, roll, aperture):
    s = _setup()
    q, rng = _collar()
    truth = np.array([1.0, 0.5, zoom, roll])  # 1% zoom about the face's centre: the collar spreads by +-1 px
    goal = apply_similarity(truth, q, s.centre) + rng.normal(0, 0.2, q.shape)
    mats = aperture * np.broadcast_to(np.eye(2), (len(q), 2, 2))  # real apertures weigh below 1
    fit = anchor_fit(s, np.zeros(4), (q, goal, mats), OPTS, shift_first=True)
    assert not fit[2]
    sim = stabilise(s, np.zeros(4), fit, OPTS)
    np.testing.assert_allclose(sim[:2], truth[:2], atol=0.3)
    np.testing.assert_allclose(sim[2:], truth[2:], atol=0.005)


def test_frame_shift_needs_agreement():
    rng = np.random.default_rng(1)
    flow = np.array([1.5, -2.0]) + rng.normal(0, 0.2, (200, 2))
    flow[:40] += (3.0, 4.0)  # a minority moves (a jaw)
    np.testing.assert_allclose(frame_shift(flow, OPTS, 0.5), (1.5, -2.0), atol=0.1)
    assert frame_shift(flow, OPTS, 5.0) is None  # shorter than min_px
    turned = rng.uniform(-6, 6, (200, 2))  # a turned head spreads the flow
    assert frame_shift(turned, OPTS, 0.0) is None


def _method_with_points_flow(flow: np.ndarray) -> Method:
    m = Method()
    m._flow = flow  # the solve points' flow (Method._correspondences)
    return m


def test_frame_on_a_bust_is_the_points_shift():
    rng = np.random.default_rng(2)
    m = _method_with_points_flow(np.array([2.0, -3.0]) + rng.normal(0, 0.2, (300, 2)))
    frame = m._frame(None, np.zeros(4))
    np.testing.assert_allclose(frame, (2.0, -3.0, 0.0, 0.0), atol=0.1)
    assert m._frame(frame, np.ones(4)) is frame  # measured once, then it stays
    small = _method_with_points_flow(np.array([0.2, 0.1]) + rng.normal(0, 0.05, (300, 2)))
    assert small._frame(None, np.zeros(4)) is None  # below stab_min_px: not a shift of the frame
