"""The parts of a frame's fit that every caller shares (the chain itself: rigfit_trainer.pipeline).

`job_space` (the control space a job fits), `pool_render` (its render function), `start_point` (where a frame's fit starts), `fit_frame` (one frame with the face checks) and
`frame_fields` (the animation frame's fields). Ground truth never enters here.

Every frame goes through `fit_frame`: a target that does not look like the rig's face is not fitted (flag
`no_face`, the start pose held); a fit whose render does not explain the target (flag `low_confidence`) is
replaced by the start pose too, so a blank or unrelated frame never yields a wild pose
(rigfit_trainer.confidence).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigfit_proto.client import RenderPool
from rigfit_proto.job import JobOptions
from rigfit_proto.protocol import MAX_POSES
from rigfit_proto.registration import Registration

from .confidence import FaceCheck
from .imaging import pixel_loss, prepare
from .methods.base import FitResult, Progress
from .params import ControlSpace, HeadRow, head_row, key_neutrals


log = logging.getLogger("rigfit.fit")


def head_for(reg: Registration, reg_dir: str | Path, options: JobOptions) -> HeadRow | None:
    """The head row to fit (job option `head_motion`), or None. A rig without one (no rig model, a constrained
    head bone: params.head_row) is fitted without it: a warning in the log, not a failure."""
    if not options.head_motion:
        return None
    why: list[str] = []
    head = head_row(reg, reg_dir, why)
    if head is None:
        log.warning("head_motion: the head is not fitted (the face is): %s", "; ".join(why))
    elif head.note:
        log.warning("head_motion: %s", head.note)
    return head


def job_space(reg: Registration, reg_dir: str | Path, options: JobOptions, head: HeadRow | None | bool = True
              ) -> ControlSpace:
    """The control space a job fits: its `bones`, every registered shape key around the rig's own neutral value
    (rig_model.npz `key_neutral`: a key the rig file leaves at 0.3 is 0.3 at neutral, not 0) and the head row
    (`head_for`, or the given `head`: a cached head_for result)."""
    row = head_for(reg, reg_dir, options) if head is True else head
    return ControlSpace(reg, options.bones, key_neutral=key_neutrals(reg_dir), head=row or None)


def pool_render(pool: RenderPool, rig, space: ControlSpace, spread: int = 1) -> Callable[[list], list]:
    """The render function of the methods: a list of u -> their images through the pool's rig handle, in
    batches of at most MAX_POSES, split into at least `spread` batches (one per worker, for long lists)."""
    def render(us: list[np.ndarray]) -> list[np.ndarray]:
        poses = space.to_poses(us)
        step = min(MAX_POSES, max(1, -(-len(poses) // max(spread, 1))))
        chunks = [poses[i:i + step] for i in range(0, len(poses), step)]
        return [img for batch in pool.render_batches(rig, chunks) for img in batch]

    return render


def start_point(space: ControlSpace, render, target: np.ndarray, prev: np.ndarray | None,
                neutral_img: np.ndarray, encoder=None) -> np.ndarray:
    """Where a frame's fit starts: the best by pixel loss of neutral, the previous frame's fit `prev` (a warm
    start; None or neutral: none) and the prepared start encoder's prediction for the target (`encoder`, a
    rigfit_trainer.start_encoder.StartEncoder, or None). One batch of at most 2 renders (none for neutral)."""
    neutral = space.neutral()
    cands = [c for c in (prev, encoder.predict(target) if encoder is not None else None)
             if c is not None and not np.array_equal(c, neutral)]
    if not cands:
        return neutral
    goal = prepare(target)
    losses = [pixel_loss(prepare(img), goal) for img in render(cands)]
    best = int(np.argmin(losses))
    return cands[best] if losses[best] < pixel_loss(prepare(neutral_img), goal) else neutral


def load_encoder(reg_dir: str | Path, space: ControlSpace):
    """The registration's prepared start encoder for this space (`rigfit prepare`), or None."""
    from .start_encoder import load

    return load(reg_dir, space)


@dataclass
class FrameFit:
    u: np.ndarray  # (C, 6) the frame's parameters (the fit, or the held start pose)
    loss: float  # pixel loss of u's image against the target
    renders: int
    stopped: str  # the method's reason, or "no_face" / "low_confidence" when the start pose was held
    confidence: float
    flags: list[str]
    image: np.ndarray  # the image `loss` compares (the fit's render or view)


def fit_frame(method, check: FaceCheck, target: np.ndarray, space: ControlSpace, render, budget, init: np.ndarray,
              stop: threading.Event | None = None, progress: Callable[[Progress], None] | None = None) -> FrameFit:
    """One frame through `method` from `init`, with the checks of the module docstring."""
    def held(flag: str, renders: int, confidence: float) -> FrameFit:
        (img,) = render([init])
        return FrameFit(np.array(init, copy=True), pixel_loss(prepare(img), prepare(target)), renders + 1, flag,
                        confidence, [flag], img)

    if check.no_face(target):
        return held("no_face", 0, 0.0)
    res: FitResult = method.fit(target, space, render, budget, init=init, progress=progress, stop=stop)
    img = res.image if res.image is not None else render([res.u])[0]
    renders = res.renders + (res.image is None)
    confidence, flags = check.assess(target, img)
    if "low_confidence" in flags:
        return held("low_confidence", renders, confidence)
    return FrameFit(res.u, res.loss, renders, res.stopped, confidence, flags, img)


def frame_fields(space: ControlSpace, fit: FrameFit, expressiveness: float) -> dict:
    """The animation frame's fields of a fitted frame (docs/contract.md): loss, confidence, flags, bones (absolute
    channels), shape_keys."""
    pose = space.to_pose(fit.u, expressiveness)
    return {"loss": fit.loss, "confidence": fit.confidence, "flags": fit.flags,
            "bones": {b: ch.model_dump(exclude_none=True) for b, ch in pose.bones.items()},
            "shape_keys": dict(pose.shape_keys)}
