"""CMA-ES (the `cma` package) over the free parameters, a derivative-free baseline against the render pool.

    Method(seed=1).fit(target, space, render, budget, init=u0)

The search vector x is u[space.free] (flattened, registration order; locked axes keep init's values), bounded
to [0, 1] by cma's bound transform, started at x0 = init (default space.neutral()) with step sigma0 (option,
default 0.25 of the unit range) and the package's default population size 4 + 3 ln(dim) (option `popsize`
overrides it). The fitness of a candidate is the pixel loss (`imaging.prepare` + `imaging.pixel_loss`) of its
render against the prepared target; each generation is rendered in ONE batch.

Contract (see base.py): init is rendered first, so the result is never worse than init; the fit stops with
"budget" / "stopped" when the Tracker says so (a last generation is cut to the renders left, so the renders
budget is never exceeded; a cut generation is offered to the tracker but not told to cma) and "converged"
when cma's own stop criteria fire. One iteration = one generation (the init render counts as one). Progress
is reported once per generation. Deterministic for a given `seed` (a positive int): cma draws from a private
numpy Generator, never the global numpy random state.

Limits: with dim ~ 100 and a few thousand renders CMA-ES sees only ~100 generations, far too few to learn a
covariance (that takes ~dim^2 / popsize generations), so it behaves like an isotropic evolution strategy whose
random moves of the many controls that do not matter for the target are only slowly undone.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Callable

import numpy as np

from pydantic import Field

from rigfit_trainer.imaging import prepare
from rigfit_trainer.methods.base import (Budget, FitResult, MethodOptions, Progress, RegContext, RenderFn, Tracker,
                                         score, start_point, WholeInt)
from rigfit_trainer.params import ControlSpace


class Options(MethodOptions):
    """CMA-ES's options (docs/contract.md "Job options")."""

    sigma0: float = Field(0.25, gt=0)  # initial step, in the unit range
    seed: int = Field(1, ge=1)  # a positive int (cma would take 0 as "seed from the clock")
    popsize: WholeInt | None = Field(None, ge=2)  # None: cma's default 4 + floor(3 ln dim)


class Method:
    """CMA-ES (module docstring). Options: `Options`; unknown ones raise ValueError. Needs no context."""

    name = "cmaes"

    def __init__(self, ctx: RegContext | None = None, **options):
        self.options = Options.parse(options)

    def fit(self, target: np.ndarray, space: ControlSpace, render: RenderFn, budget: Budget,
            init: np.ndarray | None = None, progress: Callable[[Progress], None] | None = None,
            stop: threading.Event | None = None) -> FitResult:
        with warnings.catch_warnings():  # cma warns that matplotlib (plotting only) is missing
            warnings.simplefilter("ignore")
            import cma

        o = self.options
        goal = prepare(target)
        tracker = Tracker(render, budget, stop, progress)
        base = start_point(space, init)
        free = space.free
        if (why := tracker.exhausted()) is not None:
            return tracker.result(why)
        score(tracker, goal, [base])
        tracker.iterations += 1
        if space.dim == 0:
            return tracker.result("converged")

        def embed(x: np.ndarray) -> np.ndarray:
            u = base.copy()
            u[free] = np.clip(x, 0.0, 1.0)
            return u

        rng = np.random.default_rng(int(o.seed))
        opts = {"bounds": [0.0, 1.0], "seed": np.nan, "randn": lambda *shape: rng.standard_normal(shape),
                "verbose": -9, "verb_disp": 0, "verb_log": 0}
        if o.popsize is not None:
            opts["popsize"] = int(o.popsize)
        if space.dim == 1:  # cma needs dim >= 2 for its sampler: add a dummy coordinate that is ignored
            es = cma.CMAEvolutionStrategy(np.append(base[free], 0.5), o.sigma0, opts)
            unpad = lambda x: np.asarray(x)[:1]  # noqa: E731
        else:
            es = cma.CMAEvolutionStrategy(base[free], o.sigma0, opts)
            unpad = np.asarray
        while not es.stop():
            if (why := tracker.exhausted()) is not None:
                return tracker.result(why)
            xs = es.ask()
            losses = score(tracker, goal, [embed(unpad(x)) for x in xs])
            tracker.iterations += 1
            if len(losses) < len(xs):
                return tracker.result("budget")
            es.tell(xs, losses)
            tracker.report(pixel=min(losses), sigma=float(es.sigma))
        return tracker.result("converged")
