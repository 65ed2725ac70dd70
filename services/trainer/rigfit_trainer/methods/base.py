"""The contract every fitting method follows (analysis by synthesis against the render pool).

    result = Method(**options).fit(target, space, render, budget, init=u0, progress=cb, stop=event)

- target: (H, W, 3) uint8 RGB frame (already at the registration's resolution).
- space: rigfit_trainer.params.ControlSpace; parameters u are (C, 6) arrays in [0, 1] (bone rows, then
  shape-key rows with only axis 0 free: a method needs no special case, `space.free` says what to search).
- render(us) -> list of (H, W, 3) uint8: renders a list of parameter arrays (one batch through the pool).
- budget: at most `renders` renders, `seconds` wall time, `iterations` method iterations (any may be None);
  the method checks it and returns its BEST parameters so far when it runs out or `stop` is set.
- progress(Progress) is called now and then (iteration, renders, best loss, optional preview image).
A method never sees ground truth; it only compares renders with the target.

    Method(ctx, **options)   # ctx: the RegContext of the rig (None where a method needs nothing of it)

Options are a frozen, strict pydantic model per method (MethodOptions: defaults and bounds, parsed once in
the constructor); an unknown name or a bad value raises a one-line ValueError. What a method takes from the
registration (its folder and rig model, the impact tree) comes in the RegContext, never as an option.
Shared helpers: `start_point` (a method's start u) and `score` (render a batch, offer each to the Tracker).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, TypeVar

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError

from rigfit_proto.job import Budget  # noqa: F401  (the job's per-frame budget, defined with the job options)
from rigfit_proto.registration import Registration

from ..imaging import pixel_loss, prepare

RenderFn = Callable[[list[np.ndarray]], list[np.ndarray]]


@dataclass(frozen=True)
class RegContext:
    """What a method may take from the registration it fits: the registration and its folder (rig_model.npz
    beside registration.json); `rig_model` (registration.json's summary) and `impact_tree` are its parts."""

    registration: Registration
    folder: Path

    @classmethod
    def load(cls, folder: str | Path, reg: Registration | None = None) -> RegContext:
        return cls(reg if reg is not None else Registration.load(folder), Path(folder))

    @property
    def rig_model(self):
        return self.registration.rig_model

    @property
    def impact_tree(self):
        return self.registration.impact_tree


M = TypeVar("M", bound="MethodOptions")


def _whole(v):
    return int(v) if isinstance(v, float) and v.is_integer() else v


WholeInt = Annotated[int, BeforeValidator(_whole)]  # an integer option: a whole float (8.0) counts, "8" does not


class MethodOptions(BaseModel):
    """A method's options: fields with defaults and bounds, frozen and strict (no string is read as a
    number, no number as a bool); `parse` is the one way in."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    @classmethod
    def parse(cls: type[M], options: dict) -> M:
        """The options from a dict; ValueError in one line naming the unknown option or the bad value."""
        try:
            return cls(**options)
        except ValidationError as e:
            known = sorted(cls.model_fields)
            unknown = sorted(set(options) - set(known))
            if unknown:
                raise ValueError(f"unknown option {', '.join(unknown)} (known: {', '.join(known)})") from None
            err = e.errors()[0]
            name = str(err["loc"][0]) if err["loc"] else "options"
            msg = err["msg"][:1].lower() + err["msg"][1:]
            raise ValueError(f"{name}: {msg}, got {err.get('input')!r}") from None


@dataclass
class Progress:
    iteration: int
    renders: int
    loss: float
    losses: dict = field(default_factory=dict)
    preview: np.ndarray | None = None


@dataclass
class FitResult:
    u: np.ndarray  # (C, 6) best parameters found
    loss: float  # pixel loss of u's render against the target
    renders: int
    iterations: int
    seconds: float
    stopped: str  # why it stopped: "converged", "budget", "stopped"
    image: np.ndarray | None = None  # the image whose loss is `loss`, when the method kept it (else None)


class Tracker:
    """Counts renders against the budget and keeps the best parameters seen (methods use it)."""

    def __init__(self, render: RenderFn, budget: Budget, stop: threading.Event | None = None,
                 progress: Callable[[Progress], None] | None = None):
        self._render, self.budget, self.stop_event, self.progress = render, budget, stop, progress
        self.renders, self.iterations, self.t0 = 0, 0, time.monotonic()
        self.best_u, self.best_loss, self.best_image = None, float("inf"), None

    def render(self, us: list[np.ndarray]) -> list[np.ndarray]:
        imgs = self._render(us)
        self.renders += len(us)
        return imgs

    def offer(self, u: np.ndarray, loss: float, image: np.ndarray | None = None) -> None:
        """A candidate and its pixel loss (and, optionally, the image compared: kept with the best)."""
        if loss < self.best_loss:
            self.best_u, self.best_loss, self.best_image = np.array(u, copy=True), float(loss), image

    def left(self) -> int | None:
        """Renders left (None: unbounded by renders)."""
        return None if self.budget.renders is None else self.budget.renders - self.renders

    def exhausted(self) -> str | None:
        if self.stop_event is not None and self.stop_event.is_set():
            return "stopped"
        b = self.budget
        if b.renders is not None and self.renders >= b.renders:
            return "budget"
        if b.seconds is not None and time.monotonic() - self.t0 >= b.seconds:
            return "budget"
        if b.iterations is not None and self.iterations >= b.iterations:
            return "budget"
        return None

    def report(self, **losses) -> None:
        if self.progress is not None:
            self.progress(Progress(self.iterations, self.renders, self.best_loss, losses))

    def result(self, stopped: str) -> FitResult:
        return FitResult(self.best_u, self.best_loss, self.renders, self.iterations, time.monotonic() - self.t0,
                         stopped, self.best_image)


def start_point(space, init: np.ndarray | None) -> np.ndarray:
    """(C, 6) float copy of init (default space.neutral()), free axes clipped to [0, 1]."""
    u = space.neutral() if init is None else np.array(init, np.float64).reshape(space.shape)
    return np.where(space.free, np.clip(u, 0.0, 1.0), u)


def score(tracker: Tracker, goal: np.ndarray, us: list[np.ndarray]) -> list[float]:
    """Render `us` in one batch (cut to the renders left in the budget), return their pixel losses against
    the prepared `goal` and offer each to the tracker. May return fewer losses than `us` (budget)."""
    left = tracker.left()
    if left is not None:
        us = us[:max(left, 0)]
    if not us:
        return []
    imgs = tracker.render(us)
    if len(imgs) != len(us):
        raise RuntimeError(f"render returned {len(imgs)} images for {len(us)} poses")
    losses = []
    for u, img in zip(us, imgs):
        p = prepare(img)
        if p.shape != goal.shape:
            raise ValueError(f"render is {img.shape[1]}x{img.shape[0]} but the target is "
                             f"{goal.shape[1]}x{goal.shape[0]}: resample the target to the registration's resolution")
        loss = pixel_loss(p, goal)
        tracker.offer(u, loss)
        losses.append(loss)
    return losses
