"""Fitting a sequence of frames: the loop behind `rigfit fit` (and, later, the gateway's trainers).

fit_frames(reg_dir, frames, options, pool) renders through a RenderPool (embedded or remote: one code
path), fits every frame in order with the chosen method (a single frame starts from neutral; each next
frame warm-starts from the previous fit; with a prepared start encoder, `rigfit prepare`, its prediction for
the frame is a candidate start too) and returns the animation document (format rigfit.animation/1)
plus the frames it could not fit. Ground truth never enters here.

Every frame (here and in the gateway's trainer) goes through `fit_frame`: a target that does not look like
the rig's face is not fitted (flag `no_face`, the start pose held); a fit whose render does not explain the
target (flag `low_confidence`) is replaced by the start pose too, so a blank or unrelated frame never
yields a wild pose (rigfit_trainer.confidence). With `smoothing` > 0 the finished sequence is smoothed
(rigfit_trainer.smoothing; the per-frame `loss` stays the unsmoothed fit's).
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigfit_proto.bundle import bundle_id
from rigfit_proto.client import RenderPool
from rigfit_proto.errors import RigfitError
from rigfit_proto.frames import FrameError
from rigfit_proto.job import JobOptions, resolve_method
from rigfit_proto.protocol import MAX_POSES
from rigfit_proto.registration import Registration
from rigfit_proto.smoothing import smooth_frames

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


def load_method(name: str, options: dict):
    """The Method class of rigfit_trainer.methods.<name>, built with its options (ValueError if unknown)."""
    module = importlib.import_module(f"rigfit_trainer.methods.{name}")
    return module.Method(**options)


def method_for(name: str, options: dict, reg: Registration, reg_dir: str | Path):
    """The method `name` for a registration: its options plus what the method takes from the registration
    (approximator: the impact tree, for its control order; flow: the folder, for the rig model). Raises
    RigfitError (naming the method) when the method refuses its options or the rig."""
    options = dict(options)
    if name == "approximator":  # controls in impact-tree order: parents before children
        options["impact_tree"] = reg.impact_tree
    if name == "flow":  # it solves through the registration's rig model
        options["reg_dir"] = str(reg_dir)
    try:
        return load_method(name, options)
    except (ValueError, TypeError) as e:
        raise RigfitError(f"method {name}: {e}") from None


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


@dataclass
class FrameReport:
    n: int
    source: str
    loss: float
    neutral_loss: float
    renders: int
    seconds: float
    preview: tuple[np.ndarray, np.ndarray] | None = None  # (target, fit) RGB


@dataclass
class FitOutcome:
    animation: dict
    failed: list[tuple[str, str]] = field(default_factory=list)  # (source, why)
    reports: list[FrameReport] = field(default_factory=list)


def fit_frames(reg_dir: str | Path, frames: Iterable, options: JobOptions, pool: RenderPool, *, fps: float = 24.0,
               start_frame: int = 0, on_frame: Callable[[FrameReport], None] | None = None,
               on_progress: Callable[[Progress], None] | None = None, stop: threading.Event | None = None,
               keep_previews: bool = False) -> FitOutcome:
    """Fit every frame; a frame that fails (unreadable, wrong size, refused by the pool) is named, not fatal."""
    reg = Registration.load(reg_dir)
    space = job_space(reg, reg_dir, options)
    rig = pool.add_rig(reg_dir)

    render = pool_render(pool, rig, space)
    name = resolve_method(options.method, reg)
    method = method_for(name, options.method_options, reg, reg_dir)
    (neutral_img,) = render([space.neutral()])
    check = FaceCheck(neutral_img)
    encoder = load_encoder(reg_dir, space)
    out = {"format": "rigfit.animation/1", "rig_sha256": reg.rig.sha256, "armature": reg.rig.armature,
           "fps": fps, "start_frame": start_frame, "frames": [],
           "registration_bundle": bundle_id(reg_dir), "method": name}
    outcome = FitOutcome(out)
    u_prev = space.neutral()
    for n, item in enumerate(frames):
        if stop is not None and stop.is_set():
            break
        if isinstance(item, FrameError):
            outcome.failed.append((item.source, item.message))
            continue
        source, target = item
        t0 = time.monotonic()
        try:
            init = start_point(space, render, target, u_prev if n else None, neutral_img, encoder)
            result = fit_frame(method, check, target, space, render, options.to_budget(), init, stop, on_progress)
        except Exception as e:  # noqa: BLE001 - one frame's failure (a pool error) must not lose the others
            outcome.failed.append((source, f"{type(e).__name__}: {e}"))
            continue
        u_prev = result.u
        out["frames"].append({"frame": start_frame + n, "source": source,
                              **frame_fields(space, result, options.expressiveness)})
        report = FrameReport(n, source, result.loss, pixel_loss(prepare(target), prepare(neutral_img)),
                             result.renders, time.monotonic() - t0)
        if keep_previews:
            report.preview = (target, result.image)
        outcome.reports.append(report)
        if on_frame is not None:
            on_frame(report)
    if options.smoothing > 0:
        out["frames"] = smooth_frames(out["frames"], options.smoothing, fps)
    return outcome
