"""The start as a candidate of method flow (`keep_start`): the start's own image moved by the similarities a fit
measured, scored against the fit's image by the colour-blind loss (imaging.affine_loss). Why: docs/fitting.md
("A fit is never worse than its start") and docs/zoo.md ("The start candidate and `keep_start`").
"""

from __future__ import annotations

import numpy as np

from rigfit_trainer.imaging import affine_loss, clamp, prepare
from rigfit_trainer.methods.flow_setup import FlowSetup, refine_shift


def start_candidate(s: FlowSetup, start_img: np.ndarray, best_img: np.ndarray, target: np.ndarray,
                    goal: np.ndarray, sims: list[np.ndarray], bounds: np.ndarray, blur: float,
                    warm: bool) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """The start's image under each similarity of `sims` (the fit's, each descent's first flow's; from a cold
    start each also with the sub-pixel rest of the frame's shift: flow_setup.refine_shift), the closest to the
    prepared target `goal` by affine_loss -> (the share by which the fit's image `best_img` lowers that loss,
    the similarity, the start's moved image, its prepared view clamped to `bounds`)."""
    warped = [s.warp(start_img, sim) for sim in sims]
    if not warm:  # each also with the sub-pixel rest of the frame's shift
        rests = [x + d for x, w in zip(sims, warped) if (d := refine_shift(s, w, target, blur)) is not None]
        sims, warped = list(sims) + rests, warped + [s.warp(start_img, x) for x in rests]
    views = [prepare(clamp(w, bounds)) for w in warped]
    losses = [affine_loss(v, goal) for v in views]
    pick = int(np.argmin(losses))
    start, best = losses[pick], affine_loss(prepare(clamp(best_img, bounds)), goal)
    return float((start - best) / max(start, 1e-12)), sims[pick], warped[pick], views[pick]
