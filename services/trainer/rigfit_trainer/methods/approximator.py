"""The thesis's "approximator" (section 3.4): a coordinate-wise interval-halving search, the classical baseline.

    Method(RegContext.load(reg_dir), passes=2, start_interval=1.0, min_step=1/64).fit(target, space, render, budget)

For each control, in impact-tree order (parents before children: a depth-first walk of `impact_tree`;
controls the tree does not name follow in the space's order; the space's head row, the parent of all, comes
first and its shape-key rows last), and each
of its 6 axes that is free (a shape-key row: axis 0, its value), in the unit range: the interval of width w
(first `start_interval`) is centred on the axis's current value; its minimum, centre and maximum (clipped to
[0, 1]) are rendered in ONE batch and compared with the prepared target (`imaging.prepare` +
`imaging.pixel_loss`); the best becomes the new centre and w halves, until w < `min_step`. Then the next axis /
control. `passes` repeats the whole walk, pass p starting from `start_interval * pass_shrink**p`.

Contract (see base.py): returns Tracker.result(...) with the best parameters seen (never worse than `init`,
which is rendered first); stops with "budget" / "stopped" when the Tracker says so, else "converged". A batch
is cut to the renders left, so the renders budget is never exceeded. Locked axes (space.free False) keep
init's values. One iteration = one rendered batch. Progress is reported once per control.

Renders are deterministic, so by default (`reuse_centre=True`) the centre, whose loss is already known (it is
the current point), is not rendered again: a batch holds the 2 (or, at a bound, 1) new candidates. Set
`reuse_centre=False` for the literal 3-render batches.

Limits: axes are searched one at a time (no coupled moves, e.g. jaw rotation vs. jaw location), the result of
an axis is final within a pass, and the grid (min / centre / max of a halving interval) can miss a narrow
optimum between its points; it never extrapolates (thesis: "unable to extrapolate").
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from pydantic import Field

from rigfit_trainer.imaging import prepare
from rigfit_trainer.methods.base import (Budget, FitResult, MethodOptions, Progress, RegContext, RenderFn, Tracker,
                                         score, start_point, WholeInt)
from rigfit_trainer.params import ControlSpace

class Options(MethodOptions):
    """The approximator's options (docs/contract.md "Job options")."""

    passes: WholeInt = Field(2, ge=1)  # walks over all controls
    start_interval: float = Field(1.0, gt=0, le=1)  # interval width of the first pass, in the unit range
    min_step: float = Field(1.0 / 64, gt=0, le=1)  # an axis stops when its interval is below this width
    pass_shrink: float = Field(0.5, gt=0, le=1)  # pass p starts with start_interval * pass_shrink**p
    reuse_centre: bool = True  # do not re-render the centre (its loss is known)


def impact_order(names: list[str], tree) -> list[int]:
    """Indices into `names`, parents before children: a depth-first (pre-order) walk of the impact tree
    (ImpactNode, its dict, a Registration or None); names the tree lacks follow in their own order."""
    if tree is not None and hasattr(tree, "impact_tree"):  # a Registration
        tree = tree.impact_tree
    if tree is not None and hasattr(tree, "model_dump"):
        tree = tree.model_dump()
    index = {n: i for i, n in enumerate(names)}
    order: list[int] = []
    stack = [tree] if tree else []
    while stack:
        node = stack.pop()
        i = index.get(node.get("name"))
        if i is not None and i not in order:
            order.append(i)
        stack.extend(reversed(node.get("children") or []))
    return order + [i for i in range(len(names)) if i not in order]


class Method:
    """The approximator (module docstring). Options: `Options`; unknown ones raise ValueError. The context's
    impact tree orders the controls (no context: the space's order)."""

    name = "approximator"

    def __init__(self, ctx: RegContext | None = None, **options):
        self.options = Options.parse(options)
        self.impact_tree = ctx.impact_tree if ctx is not None else None

    def fit(self, target: np.ndarray, space: ControlSpace, render: RenderFn, budget: Budget,
            init: np.ndarray | None = None, progress: Callable[[Progress], None] | None = None,
            stop: threading.Event | None = None) -> FitResult:
        o = self.options
        goal = prepare(target)
        tracker = Tracker(render, budget, stop, progress)
        u = start_point(space, init)
        if (why := tracker.exhausted()) is not None:
            return tracker.result(why)
        (loss,) = score(tracker, goal, [u])
        tracker.iterations += 1
        # the head row first (every control hangs below it), the other bone rows in impact-tree order, then the
        # shape-key rows (not in the tree)
        nb, head = space.n_bones, getattr(space, "head_row", None)
        order = impact_order(space.names[:nb], self.impact_tree) + list(range(nb, len(space.names)))
        if head is not None:
            order = [head] + [i for i in order if i != head]
        for p in range(int(o.passes)):
            w0 = o.start_interval * o.pass_shrink ** p
            for c in order:
                for a in np.flatnonzero(space.free[c]):
                    w = w0
                    while w >= o.min_step:
                        if (why := tracker.exhausted()) is not None:
                            return tracker.result(why)
                        centre = u[c, a]
                        points = [float(np.clip(centre - w / 2, 0, 1)), centre, float(np.clip(centre + w / 2, 0, 1))]
                        points = list(dict.fromkeys(points))  # a bound clips a candidate onto the centre
                        if o.reuse_centre:
                            points.remove(centre)
                        cands = []
                        for v in points:
                            uc = u.copy()
                            uc[c, a] = v
                            cands.append(uc)
                        losses = score(tracker, goal, cands)
                        tracker.iterations += 1
                        for v, lv in zip(points, losses):
                            if lv < loss or (v == centre and lv <= loss):  # ties keep the centre
                                loss, u[c, a] = lv, v
                        w /= 2
                tracker.report(pixel=loss)
        return tracker.result("converged")
