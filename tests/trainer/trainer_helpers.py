"""Helpers shared by the fitting tests (tests/trainer is on sys.path when its test modules run)."""

from __future__ import annotations

import numpy as np

from rigfit_proto.registration import Registration
from rigfit_trainer.params import ControlSpace


def jaw_open_gt(reg: Registration, space: ControlSpace, frac: float = 0.8) -> np.ndarray:
    """u of the neutral pose with the jaw opened: rotation about its local X at `frac` of the range's top."""
    j = space.names.index("jaw")
    lo, hi = reg.control("jaw").search_space.rotation_euler_deg[0]
    gt = space.neutral()
    gt[j, 3] = (frac * hi - lo) / (hi - lo)
    return gt
