"""One frame path for every caller: a rig and a job's options, and the chain each frame goes through.

    outcome = fit_frames(reg_dir, frames, options, pool)   # `rigfit fit`: a sequence through one pipeline
    pipe = RigPipeline(reg_dir, options, pool)        # space, render function, method, neutral, face check, encoder
    method = build_method(name, method_options, ctx)  # a method alone (the benches), ctx = RegContext.load(reg_dir)
    ctx, space = rig_space(reg_dir, options)          # a job's registration context and space (`rigfit prepare`)
    fit = pipe.fit(target, prev=None)                 # start point (previous u / start encoder) -> fit_frame
    fields = pipe.fields(fit)                         # the animation frame's fields, and `params` (the u itself)
    prev = pipe.prev_from(result)                     # the u a stored result warm-starts the next frame from

`rigfit fit` (fit_frames, below), the trainer daemon (a job's frames, each claimed on its own) and the benches use
it, so a fitting change is made once; `rigfit prepare` trains for the space of `rig_space` (the pipeline's own),
and the benches that fit without the face checks build their methods with `build_method`, the one place a method meets its registration context (methods.base.RegContext:
the registration, its folder and rig model, the impact tree). A result keeps its parameters (`params`, the space's u as nested lists):
the next frame warm-starts from exactly that u on both paths; a result without them (or from another space)
is read back from its absolute pose. `params` is internal: exports leave it out.
"""

from __future__ import annotations

import importlib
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
from rigfit_proto.registration import Registration
from rigfit_proto.smoothing import smooth_frames

from .confidence import FaceCheck
from .fit import FrameFit, fit_frame, frame_fields, job_space, load_encoder, pool_render, start_point
from .imaging import pixel_loss, prepare
from .methods.base import Progress, RegContext
from .params import ControlSpace, HeadRow
from .timing import timed_fn


def build_method(name: str, options: dict, ctx: RegContext):
    """rigfit_trainer.methods.<name>.Method built with its options and the registration context. Raises
    RigfitError naming the method when it refuses its options (a rig it cannot fit: at its first fit)."""
    module = importlib.import_module(f"rigfit_trainer.methods.{name}")
    try:
        return module.Method(ctx, **options)
    except (ValueError, TypeError) as e:
        raise RigfitError(f"method {name}: {e}") from None


def rig_space(reg_dir: str | Path, options: JobOptions, *, reg: Registration | None = None,
              head: HeadRow | None | bool = True) -> tuple[RegContext, ControlSpace]:
    """The registration context and the control space a job with `options` fits (fit.job_space; `head`: a
    cached fit.head_for result, or True to look it up)."""
    ctx = RegContext.load(reg_dir, reg)
    return ctx, job_space(ctx.registration, reg_dir, options, head=head)


class RigPipeline:
    """A registration + job options, ready to fit frames (module docstring). Raises RigfitError (the method
    refuses the rig or its options) and ValueError (a `bones` name the rig lacks)."""

    def __init__(self, reg_dir: str | Path, options: JobOptions, pool: RenderPool, *, reg: Registration | None = None,
                 rig=None, head: HeadRow | None | bool = True):
        self.reg_dir, self.options = Path(reg_dir), options
        self.ctx, self.space = rig_space(reg_dir, options, reg=reg, head=head)
        self.reg = self.ctx.registration
        self.rig = rig if rig is not None else pool.add_rig(reg_dir)
        self.render = timed_fn("render", pool_render(pool, self.rig, self.space))  # timing: off unless enabled
        self.method_name = resolve_method(options.method, self.reg)
        self.method = build_method(self.method_name, options.method_options, self.ctx)
        (self.neutral_img,) = self.render([self.space.neutral()])
        self.check = FaceCheck(self.neutral_img)
        self.encoder = load_encoder(reg_dir, self.space)

    def fit(self, target: np.ndarray, prev: np.ndarray | None = None, stop: threading.Event | None = None,
            progress: Callable[[Progress], None] | None = None) -> FrameFit:
        """One frame: the best start of neutral, `prev` (the previous frame's u) and the start encoder's
        prediction, then the method with the face checks (fit.fit_frame)."""
        init = start_point(self.space, self.render, target, prev, self.neutral_img, self.encoder)
        return fit_frame(self.method, self.check, target, self.space, self.render, self.options.to_budget(), init,
                         stop, progress)

    def fields(self, fit: FrameFit) -> dict:
        """The animation frame's fields of a fit, plus `params` (its u, for the next frame's warm start)."""
        return {**frame_fields(self.space, fit, self.options.expressiveness), "params": fit.u.tolist()}

    def prev_from(self, result: dict | None) -> np.ndarray | None:
        """The u a stored frame result warm-starts from: its `params` when they fit this space, else its pose."""
        if not result:
            return None
        params = result.get("params")
        if params is not None:
            u = np.asarray(params, np.float64)
            if u.shape == self.space.shape:
                return u
        if not result.get("bones"):
            return None
        return self.space.from_pose(result["bones"], self.options.expressiveness, shape_keys=result.get("shape_keys"))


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
    """Fit every frame in order through one RigPipeline (the first from neutral, each next warm-started from
    the previous fit's u); a frame that fails (unreadable, wrong size, refused by the pool) is named, not
    fatal. With `smoothing` > 0 the finished sequence is smoothed (the per-frame `loss` stays the fit's)."""
    pipe = RigPipeline(reg_dir, options, pool)
    reg = pipe.reg
    out = {"format": "rigfit.animation/1", "rig_sha256": reg.rig.sha256, "armature": reg.rig.armature,
           "fps": fps, "start_frame": start_frame, "frames": [],
           "registration_bundle": bundle_id(reg_dir), "method": pipe.method_name}
    outcome = FitOutcome(out)
    prev = None
    for n, item in enumerate(frames):
        if stop is not None and stop.is_set():
            break
        if isinstance(item, FrameError):
            outcome.failed.append((item.source, item.message))
            continue
        source, target = item
        t0 = time.monotonic()
        try:
            result = pipe.fit(target, prev, stop, on_progress)
        except Exception as e:  # noqa: BLE001 - one frame's failure (a pool error) must not lose the others
            outcome.failed.append((source, f"{type(e).__name__}: {e}"))
            continue
        fields = pipe.fields(result)
        prev = pipe.prev_from(fields)
        fields.pop("params")
        out["frames"].append({"frame": start_frame + n, "source": source, **fields})
        report = FrameReport(n, source, result.loss, pixel_loss(prepare(target), prepare(pipe.neutral_img)),
                             result.renders, time.monotonic() - t0)
        if keep_previews:
            report.preview = (target, result.image)
        outcome.reports.append(report)
        if on_frame is not None:
            on_frame(report)
    if options.smoothing > 0:
        out["frames"] = smooth_frames(out["frames"], options.smoothing, fps)
    return outcome
