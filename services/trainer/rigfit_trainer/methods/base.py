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
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rigfit_proto.job import Budget  # noqa: F401  (the job's per-frame budget, defined with the job options)

RenderFn = Callable[[list[np.ndarray]], list[np.ndarray]]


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
