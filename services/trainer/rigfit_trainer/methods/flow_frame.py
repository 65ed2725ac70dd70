"""The frame's own motion in method flow: a 2D similarity S = (tx, ty, a, b) of the whole image measured from
anchor vertices no facial control moves (`anchor_fit`, `stabilise`), a shift of the whole frame read off
the solve points' flow (`frame_shift`), a head step too small to be the head's (`head_is_noise`) and controls moved
too little to be the face's (`quiet_rows`). Why: rigfit_trainer.methods.flow's docstring and docs/fitting.md.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rigfit_trainer.methods.flow_options import FlowOptions
from rigfit_trainer.methods.flow_setup import FlowSetup, aperture_norm, huber, similarity_jacobian


def frame_shift(f: np.ndarray, o: FlowOptions, min_px: float) -> np.ndarray | None:
    """The shift of the whole frame, when the flow `f` (n, 2) at the solve points says so: (2,) px, the median
    flow, if at least `frame_agree` of the points move within `frame_tol` px of it (a jaw or a smile moves a
    minority; a turn of the head spreads the flow) and it is at least `min_px` long; else None."""
    if not o.frame_agree or len(f) < 20:
        return None
    t = np.median(f, axis=0)
    agree = float(np.mean(np.linalg.norm(f - t, axis=1) <= o.frame_tol))
    return t if agree >= o.frame_agree and np.linalg.norm(t) >= min_px else None


def head_is_noise(s: FlowSetup, cur: np.ndarray, new: np.ndarray, rows: np.ndarray, min_px: float) -> bool:
    """True when the step cur -> new changes the head row and that change alone moves none of the vertex `rows`
    by `min_px` (the rule `stabilise` applies to the similarity): on a sharp frame a head moved by a fraction of
    a pixel costs more pixel loss than the face change beside it explains (docs/fitting.md)."""
    r = s.space.head_row
    return not np.array_equal(new[r], cur[r]) and exact_quiet(s, cur, new, r, rows, min_px)


def quiet_rows(free: np.ndarray, rest: np.ndarray, new: np.ndarray, jac: np.ndarray, min_px: float) -> list[int]:
    """The rows of a space (controls, shape keys, the head; `free` (C, 6) its free axes) that `new` moves away
    from `rest` and whose move, to first order (the solve's Jacobian `jac` (n, 2, D) of its points' pixels in
    the free axes), shifts none of the points by `min_px` (the noise rule of `stabilise` and head_is_noise):
    the eyes turned by a degree or a lid moved by a hair all over a face add up to more error than the
    expression beside them (docs/fitting.md)."""
    axes = np.argwhere(free)  # (D, 2): row, channel; a row's axes are contiguous
    delta = (new - rest)[free]
    if not len(axes) or not np.any(np.abs(delta) > 1e-9):
        return []
    starts = np.flatnonzero(np.r_[True, axes[1:, 0] != axes[:-1, 0]])
    moves = np.add.reduceat(jac * delta[None, None, :], starts, axis=2)  # (n, 2, rows with free axes)
    shift = np.linalg.norm(moves, axis=1).max(axis=0, initial=0.0)
    moved = np.add.reduceat(np.abs(delta), starts) > 1e-9
    return [int(axes[k, 0]) for k, d, m in zip(starts, shift, moved) if m and d < min_px]


def exact_quiet(s: FlowSetup, rest: np.ndarray, u: np.ndarray, row: int, rows: np.ndarray, min_px: float) -> bool:
    """Whether putting `row` of u back at `rest` moves none of the vertex `rows` by `min_px` (the rig model's own
    pixels, two evaluations)."""
    back = u.copy()
    back[row] = rest[row]
    p = s.pixels(np.stack([u, back]), rows)
    return float(np.linalg.norm(p[0] - p[1], axis=1).max()) < min_px


def hold_quiet(free: np.ndarray, rest: np.ndarray, fit: tuple[np.ndarray, np.ndarray], jac: Callable[[], np.ndarray],
               min_px: float, solve: Callable[[tuple[int, ...]], tuple[np.ndarray, np.ndarray]] | None,
               check: Callable[[int, np.ndarray], bool] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The solve's (u, similarity) `fit` made again by `solve(held rows)` with its quiet rows (quiet_rows, the
    last solve's Jacobian `jac()`) held at `rest`, until none is left (3 solves at most): the others take up
    what the held ones explained. Without `solve` the quiet rows are put back at `rest` and the rest kept.
    `check(row, u)`, when given, confirms each row found to first order (exact_quiet on a control rig's
    quadratic channel model, whose channels' derivatives at neutral understate their motion)."""
    if solve is None:
        u = fit[0].copy()
        quiet = [r for r in quiet_rows(free, rest, u, jac(), min_px) if check is None or check(r, u)]
        u[quiet] = rest[quiet]
        return u, fit[1]
    held = []
    for _ in range(3):
        more = [r for r in quiet_rows(free, rest, fit[0], jac(), min_px)
                if r not in held and (check is None or check(r, fit[0]))]
        if not more:
            break
        held += more
        fit = solve(tuple(held))
    return fit


SHIFT_GAIN = 0.5  # the share by which a whole similarity must lower the anchors' robust cost below a shift's


def anchor_fit(s: FlowSetup, sim: np.ndarray, rigid, o: FlowOptions,
               shift_first: bool) -> tuple[np.ndarray, float, bool] | None:
    """The similarity that best moves the anchors' pixels q to their flow goals (aperture-weighted, Huber IRLS;
    linear in (tx, ty, a, b)) -> (it, the share of anchors within 2 `frame_tol` of it, whether it is a shift
    alone); None with fewer than 20 anchors. With `shift_first` (static anchors: a band below the face, collar
    and shoulders, pins a shift well but a scale or rotation about the face poorly, and noise there moved the
    face by a pixel) it is a shift alone when the anchors agree with one and with the whole similarity
    (`frame_agree`: where the moving head covers some of them, they agree with neither, and a shift fitted to
    them is the head's) and the whole similarity lowers their robust cost by less than SHIFT_GAIN (noise: by
    16-26%; a 1% zoom or roll of the whole frame: by 79-80%, docs/fitting.md)."""
    if rigid is None or len(rigid[0]) < 20:
        return None
    q, goal, mats = rigid
    jac = similarity_jacobian(q - s.centre)  # (n, 2, 4)
    rhs = goal - q  # model: p = q + J sim
    full = _irls(jac, rhs, mats, sim, float(o.huber), float(o.frame_tol),
                 1e-6 * np.array([1, 1, s.scale_px ** 2, s.scale_px ** 2]))
    if shift_first:
        x, agree, cost = _irls(jac[:, :, :2], rhs, mats, sim[:2], float(o.huber), float(o.frame_tol), 1e-6 * np.ones(2))
        ok = not o.frame_agree or min(agree, full[1]) >= float(o.frame_agree)  # both agree: no head in the anchors
        if ok and full[2] >= (1.0 - SHIFT_GAIN) * cost:
            return np.concatenate([x, [0.0, 0.0]]), agree, True
    return full[0], full[1], False


def stabilise(s: FlowSetup, sim: np.ndarray, fit: tuple[np.ndarray, float, bool] | None,
              o: FlowOptions) -> np.ndarray:
    """The S the anchors' fit (anchor_fit) gives: `sim` unchanged without one, when it would move the face by
    less than `stab_min_px`, or when fewer than `frame_agree` of the anchors agree with it (where the moving
    head covers or uncovers some of them, the neck and collar of a warped frame, their flow is the head's, and
    a similarity fitted to it is not the frame's)."""
    if fit is None:
        return sim
    x, agree, _ = fit
    change = np.abs(x - sim) * np.array([1.0, 1.0, s.scale_px / 2, s.scale_px / 2])  # px at the face's edge
    if change.max() < float(o.stab_min_px):
        return sim
    return x if not o.frame_agree or agree >= float(o.frame_agree) else sim


def _irls(jac: np.ndarray, rhs: np.ndarray, mats: np.ndarray, x0: np.ndarray, delta: float, tol: float,
          ridge: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Huber IRLS of rhs (n, 2) ~ jac (n, 2, D) x under the aperture metrics mats (n, 2, 2) -> (x (D,), the
    share of points whose residual is within 2 `tol` px, the mean Huber cost at x)."""
    x = np.asarray(x0, np.float64).copy()
    for _ in range(5):
        r = aperture_norm(np.einsum("nad,d->na", jac, x) - rhs, mats)
        wm = mats * np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-12))[:, None, None]
        mj = np.einsum("nab,nbd->nad", wm, jac)
        hess = np.einsum("nad,nae->de", jac, mj) + np.diag(ridge)
        x = np.linalg.solve(hess, np.einsum("nad,na->d", mj, rhs))
    r = aperture_norm(np.einsum("nad,d->na", jac, x) - rhs, mats)
    return x, float(np.mean(r <= 2.0 * tol)), float(np.mean(huber(r, delta)))
