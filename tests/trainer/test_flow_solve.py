"""Method flow's solve of one pass (Method._solve) on a synthetic rig model whose pixels are not linear in u.

The flow goals of a pass are fixed; the solve measures the Jacobian once and must still land on the pose that
the rig model itself says explains the goals (its costs read the model at each iterate). A solve that trusted
the linearisation far from u, or that stopped after one Gauss-Newton step, lands short of a large motion or
beyond it. No Blender, no torch.
"""

from __future__ import annotations

import numpy as np
import pytest

from rigfit_trainer.methods.flow import Method
from rigfit_trainer.methods.flow_setup import FlowSetup

SPAN = np.radians(120.0)  # u in [0, 1] turns the points from -60 to +60 degrees about the vertical axis


class _Space:
    def __init__(self):
        self.free = np.zeros((1, 6), bool)
        self.free[0, 3] = True  # one rotation channel


def _turning_head(n: int = 400, seed: int = 0) -> FlowSetup:
    """Points on a sphere of radius 60 px in front of an orthographic camera; u turns them (a head's yaw):
    x = centre + r (cos(theta) px + sin(theta) pz), nonlinear in theta."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3))
    pts = 60.0 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    pts = pts[pts[:, 2] > 0]  # the half facing the camera
    s = object.__new__(FlowSetup)
    s.space, s.has_head, s.centre, s.scale_px = _Space(), True, np.array([128.0, 128.0]), 120.0
    s.solve_rows = lambda face_tol: np.arange(len(pts))

    def pixels(us, rows):  # (B, 1, 6) -> (B, n, 2)
        theta = (np.asarray(us)[:, 0, 3] - 0.5) * SPAN
        c, k = np.cos(theta)[:, None], np.sin(theta)[:, None]
        p = pts[rows]
        x = 128.0 + c * p[None, :, 0] + k * p[None, :, 2]
        y = np.broadcast_to(128.0 + p[None, :, 1], x.shape)
        return np.stack([x, y], axis=2)

    s.pixels = pixels
    return s


@pytest.mark.parametrize("degrees", [8.0, 25.0, 45.0])
def test_one_solve_lands_on_the_turn_the_goals_show(degrees):
    s = _turning_head()
    m = Method(prior=0.0)  # no pull toward the start: the goals alone decide
    u0 = np.full((1, 6), 0.5)
    idx = s.solve_rows(0.0)
    m._q = s.pixels(u0[None], idx)[0]
    want = 0.5 + np.radians(degrees) / SPAN
    goal = s.pixels(np.full((1, 1, 6), want), idx)[0]  # the flow goals: the points turned by `degrees`
    mats = np.broadcast_to(np.eye(2), (len(idx), 2, 2))
    new, _ = m._solve(s, u0, np.zeros(4), u0, idx, goal, mats, fixed_sim=True)
    got = np.degrees((new[0, 3] - 0.5) * SPAN)
    assert got == pytest.approx(degrees, abs=0.05)
