"""Method "flow": dense optical flow to the target, a robust Gauss-Newton solve through the rig model with
a 2D stabilisation of the head, render-in-the-loop refinement.

    Method(RegContext.load(reg_dir), passes=8).fit(target, space, render, budget, init=u0)

Needs the rig model the registration context names (methods.base.RegContext; flow_setup.setup_for, else
ValueError: use "approximator"). Options: methods/flow_options.py (pixel lengths of a 256-pixel frame).

State per fit: u (from init, default neutral) and a 2D similarity S = (tx, ty, a, b) of the whole image (p -> c + t +
[[1+a, -b], [b, 1+a]] (p - c), c the neutral face's pixel centroid) that stabilises the target: the deepfake's head
motion and the few pixels of shift of a damaged frame. The "view" is the render at u moved by S; every pixel loss
compares the view with the target (so the result is never worse than init). The target is first put into the colours
of the start's render (imaging.match_colour: a gain and an offset per channel, a colour grade of the whole frame,
fitted on pixel pairs that their dense flow aligns, and applied only where it explains the pairs much better than no
grade), and every view is clipped where the grade clipped it. Each pass:

1. flow: view and target in gray, blurred (`blur` sigma), normalised over the frame (mean / std); OpenCV DIS dense flow
   both ways (to full resolution with `full_flow`); a vertex whose forward-backward error exceeds
   `fb_tol` px (+ 5% of its motion) is dropped.
2. correspondences at VISIBLE vertices (a point z-buffer of all vertices, `vis_cell` px cells, 3x3
   neighbourhood, `vis_depth` face heights of depth tolerance): the FACE vertices (those any free axis moves
   by > `face_tol` face heights) and the RIGID ones (no control moves them: skull, neck). Aperture: each
   residual r is measured as sqrt(r^T M r), M = T / (tr T + `aperture` * median tr T), T the view's
   structure tensor (window `tensor_sigma`): textureless skin weighs ~0, an edge constrains only its normal.
3. stabilise (`similarity` 1; with a head row see below): S from the rigid vertices' flow alone (Huber
   IRLS, linear in S; flow_frame.anchor_fit). Solving S jointly with the controls lets expressions leak into
   it; rigid vertices cannot smile. With fewer than 20 usable rigid points S stays as it is, but for a shift
   the solve points' flow agrees on (`frame_agree`): that is the frame's (Method._frame), and S takes it.
4. solve: Levenberg-Marquardt on the free parameters (clipped to [0, 1]) of
       mean_i huber(|S(P_i(u)) - goal_i|_M, `huber` px) + `prior`/2 * sum (u - init)^2
   with the rig model's own pixels at each iterate and one batched finite-difference Jacobian, measured at
   the pass's u (a warm start reuses it while u stays within `jac_reuse`: methods/flow_jacobian.py); at most
   `lm_iters` IRLS iterations, one in a descent's first pass (the largest motion, which DIS underestimates).
5. render the new (u, S), keep the best by pixel loss; a worse candidate is followed by one halfway back; at
   most `passes` solves, until the budget ends, a solve moves nothing by more than `min_step`, or an accepted
   pass lowers the pixel loss by less than `min_gain` (0) / `warm_min_gain` (a warm start) ("converged").

`self.similarity` holds the S of the best fit. With a head row (params.HeadRow: job option head_motion, on by default)
the head bone's rotation and location are parameters like the others; the rigid vertices join the solve. S then stands
for what the head cannot explain, the deepfake's camera or crop moving the whole frame: measured from the STATIC
vertices (neither the face nor the head moves them: shoulders, collar) when at least 20 are visible (a shift alone
where they agree on one and a scale or rotation lowers their robust cost by less than half: flow_frame.anchor_fit),
else solved jointly with a prior `head_sim_prior` per px^2 (30x the prior of the no-head joint case, so the head moves
first); from a cold start, a solve whose head step moves no solve point by `stab_min_px` is solved again with the head
and S held (head_is_noise). Without static vertices a shift of the whole frame (most solve points' flow agreeing on one
shift: `frame_agree`, `frame_tol`) is the frame's, not the head's or the face's (Method._frame): S starts there and its
prior pulls toward it; when the first flow of a cold start measured it, its shift is held (a bust's head and the
frame's shift explain its flow alike, and the data cannot split them; its scale and rotation stay free). When the first
flow follows less than `prealign` of the visible solve points (a motion too large for it, such as a turned and moved
head), a second descent starts from the start's image aligned onto the target (ECC, translation and rotation:
flow_setup.align_rigid); the better of the two by pixel loss is the fit. Last, the start under the fit's S (or under
the S a descent's first flow measured, from the start's own image, if that is closer) is a candidate too: from neutral,
a fit whose face change lowers the colour-blind loss of that start (imaging.affine_loss) by less than the fraction
`keep_start` explained only noise, and the start is the fit (a fit is never worse than its start; `self.start_gain`
holds the fraction; flow_start). On a control rig's channel model `keep_start` defaults to CHANNEL_KEEP_START (0.15)
instead of 0. A row (a control, a shape key, the head) whose move from neutral shifts no solve point by
`control_min_px` explains noise: it is held at neutral and the rest solved again (flow_frame.hold_quiet). Shape-key
rows (params.py) are parameters like any other. Setups are cached per (reg_dir, camera, controls).

Why it is built this way (measurements, what was tried and removed): docs/fitting.md ("flow").
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from rigfit_trainer.imaging import clamp, match_colour, pixel_loss, prepare
from rigfit_trainer.methods.base import Budget, FitResult, Progress, RegContext, RenderFn, Tracker, start_point
from rigfit_trainer.methods.flow_setup import (FlowSetup, align_rigid, aperture_norm, apply_similarity, dense_flow,
                                                huber, onto, sample_field, setup_for, similarity_jacobian, visible)
from rigfit_trainer.methods.flow_jacobian import JacobianCache, bit_reversed_rank, stable_subsample
from rigfit_trainer.methods.flow_frame import anchor_fit, frame_shift, exact_quiet, head_is_noise, hold_quiet, stabilise
from rigfit_trainer.methods.flow_options import FlowOptions
from rigfit_trainer.methods.flow_start import start_candidate
from rigfit_trainer.params import ControlSpace
from rigfit_trainer.timing import count, timed

CHANNEL_KEEP_START = 0.15  # keep_start's default on a control rig's channel model
LM_FTOL = 0.01  # a Levenberg-Marquardt step lowering the cost by less than this fraction is its last


class Method:
    """Dense flow + robust LM through the rig model + render-in-the-loop refinement (module docstring)."""

    name = "flow"

    def __init__(self, ctx: RegContext | None = None, **options):
        self.given = FlowOptions.parse(options)  # pixel lengths of a 256-pixel frame (flow_options)
        self.options = self.given  # what a fit uses: `given` at the registration's resolution
        self.ctx = ctx
        self._jac, self._rank, self._reuse, self._warm, self._full = JacobianCache(), None, 0.0, False, False
        self._bounds = np.array([[0.0] * 3, [255.0] * 3])  # what views are clamped to (imaging.match_colour)
        self._start_flow = None  # (view, target, its gray, flows) the fit measured before the first pass

    # -- one flow + solve -------------------------------------------------------------------------------
    def _correspondences(self, s: FlowSetup, u: np.ndarray, sim: np.ndarray, view: np.ndarray, target: np.ndarray):
        """Flow from the current view (the render at u moved by the similarity `sim`) to the target, sampled at
        visible vertices -> (face: indices into the face rows of those with a consistent flow, their flow
        goals (n, 2) in the target, aperture weights M (n, 2, 2); rigid: the same for the head's vertices no
        control moves, with their rig-model pixels before the similarity, or None)."""
        import cv2
        import torch

        o = self.options
        with torch.no_grad():
            world = s.full(torch.as_tensor(u[None]))[0]
            q_all = s.full.project(world).numpy()
        px_all = apply_similarity(sim, q_all, s.centre)
        vis_all = visible(px_all, s.depth(world.numpy()), view.shape[:2], float(o.vis_cell),
                          o.vis_depth * s.face_height)
        start, self._start_flow = self._start_flow, None
        if start is not None and start[0] is view and start[1] is target:  # the start's flow, measured in fit
            a, fwd, bwd = start[2:]
        else:
            a, fwd, bwd = dense_flow(s, view, target, o, back=bool(o.fb_tol), full=self._full)
        # aperture: the structure tensor of the view; textureless points weigh ~0, edges constrain only their
        # normal direction (point-to-line), corners both
        g = a.astype(np.float32) / 255.0
        ix, iy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        sig = float(o.tensor_sigma)
        tensor = np.dstack([cv2.GaussianBlur(t, (0, 0), sig) for t in (ix * ix, ix * iy, iy * iy)])

        def points(rows: np.ndarray, stable: bool = False):  # (indices into rows, goals, M) of the usable points
            p = px_all[rows]
            f = sample_field(fwd, p)
            ok = vis_all[rows] & np.isfinite(f).all(axis=1)
            if bwd is not None:
                err = np.linalg.norm(f + sample_field(bwd, p + f), axis=1)
                ok &= err <= o.fb_tol + 0.05 * np.linalg.norm(f, axis=1)
            t = sample_field(tensor, p)  # (N, 3): xx, xy, yy
            tens = np.stack([np.stack([t[:, 0], t[:, 1]], -1), np.stack([t[:, 1], t[:, 2]], -1)], -2)
            tr = t[:, 0] + t[:, 2]
            ok &= tr > 1e-12
            idx = np.flatnonzero(ok)
            if stable:  # the Jacobian cache's rows (flow_jacobian)
                if self._rank is None or len(self._rank) != len(rows):
                    self._rank = bit_reversed_rank(len(rows))
                idx = stable_subsample(idx, int(o.max_points), self._rank)
            elif len(idx) > o.max_points:
                idx = idx[np.linspace(0, len(idx) - 1, int(o.max_points)).round().astype(np.int64)]
            if o.aperture and len(idx):
                c = float(np.median(tr[idx])) * float(o.aperture)
                mats = tens[idx] / (tr[idx] + c)[:, None, None]
            else:
                mats = np.broadcast_to(np.eye(2), (len(idx), 2, 2)).copy()
            return idx, (p + f)[idx], mats

        rows = s.solve_rows(o.face_tol)
        idx, goal, mats = points(rows, stable=self._reuse > 0)
        self._flow = goal - px_all[rows][idx]  # (n, 2): the flow at the solve points (Method._frame)
        self._q = q_all[rows[idx]]  # their rig-model pixels at u (the solve's linearisation point)
        rigid = None
        anchor = s.static if s.has_head else s.rigid
        if o.similarity > 0 and len(anchor):
            r_idx, r_goal, r_mats = points(anchor)
            if len(r_idx) >= 20 or not s.has_head:  # no head row: fewer than 20 hold S (flow_frame.stabilise)
                rigid = (q_all[anchor][r_idx], r_goal, r_mats)
        self.last = {"points": len(idx), "visible": int(vis_all[rows].sum()),
                     "rigid": 0 if rigid is None else len(rigid[0])}
        return (idx, goal, mats), rigid

    def _solve(self, s: FlowSetup, u: np.ndarray, sim: np.ndarray, u0: np.ndarray, idx: np.ndarray,
               goal: np.ndarray, mats: np.ndarray, fixed_sim: bool = False, sim0: np.ndarray | None = None,
               hold_shift: bool = False, iters: int | None = None, hold_head: bool = False,
               hold: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
        """Levenberg-Marquardt (Huber IRLS on the aperture-weighted flow residuals of the solve rows `idx`, prior
        toward u0) on the free parameters and, unless fixed or replaced by a head row, the similarity (`hold_shift`:
        its shift held at `sim`'s, its scale and rotation free; `hold`: rows held at neutral; `hold_head`: the head row
        held at u's). The residuals and the costs that accept a step come from the rig model itself at each iterate;
        its Jacobian is measured once at u (one batch per pass) and kept for the pass; `iters` (`lm_iters`) at most.
        Returns (new u, new similarity)."""
        o = self.options
        free = s.space.free
        x0, x = u0[free].astype(np.float64), u[free].astype(np.float64)
        d, n = len(x), max(len(idx), 1)
        lam, delta = float(o.prior), float(o.huber)
        sim_on = o.similarity > 0 and not fixed_sim
        ls = float(o.head_sim_prior) if s.has_head else 1e-4  # with a head row: the head moves first
        lam_sim = np.array([ls, ls, ls * s.scale_px ** 2, ls * s.scale_px ** 2]) if sim_on else np.full(4, 1e12)
        sim_ref = (np.zeros(4) if sim0 is None else sim0.astype(np.float64)) if sim_on else sim.astype(np.float64)
        if sim_on and hold_shift:  # the frame's measured shift: held where it is (scale and rotation stay free)
            lam_sim[:2], sim_ref[:2] = 1e12, sim[:2]
        reg = np.concatenate([np.full(d, lam), lam_sim])
        if hold_head:  # the head row held where it is (flow_frame.head_is_noise)
            reg[:d][np.argwhere(free)[:, 0] == s.space.head_row] = 1e12
        held = np.isin(np.argwhere(free)[:, 0], hold)  # rows held at neutral (flow_frame.quiet_rows)
        reg[:d][held] = 1e12
        # the rig-model pixels q at u (before the similarity), their Jacobian (n, 2, D) (flow_jacobian)
        keep, q, jq = self._jac.get(s, u, idx, self._q, o.face_tol, float(o.fd_step), self._reuse)
        idx, goal, mats, self._last_jac = idx[keep], goal[keep], mats[keep], jq
        n = max(len(idx), 1)
        c = np.asarray(s.centre, np.float64)
        verts, exact = s.solve_rows(o.face_tol)[idx], {x.tobytes(): q}
        x0 = np.where(held, s.space.neutral()[free], x0) if hold else x0
        x = np.where(held, x0, x)

        def rig_pixels(xv):  # (n, 2) the rig model's own pixels at xv (not linearised), each point evaluated once
            if (key := xv.tobytes()) not in exact:
                uv = u.copy()
                uv[free] = xv
                exact[key] = s.pixels(uv[None], verts)[0].astype(np.float64)
            return exact[key]

        def model(xv, sv, want_jac=True):  # (n, 2) view pixels [and their Jacobian (n, 2, D + 4), jq frozen]
            rel = rig_pixels(xv) - c
            a_, b_ = 1.0 + sv[2], sv[3]
            px = c + sv[:2] + np.stack([a_ * rel[:, 0] - b_ * rel[:, 1], b_ * rel[:, 0] + a_ * rel[:, 1]], 1)
            if not want_jac:
                return px, None
            jx = np.stack([a_ * jq[:, 0] - b_ * jq[:, 1], b_ * jq[:, 0] + a_ * jq[:, 1]], 1)  # (n, 2, D)
            return px, np.concatenate([jx, similarity_jacobian(rel)], axis=2)  # (n, 2, D + 4)

        def terms(xv, sv, want_jac):  # (cost, its Gauss-Newton Hessian and gradient when want_jac)
            px, jac = model(xv, sv, want_jac)
            dz = np.concatenate([xv - x0, sv - sim_ref])
            res = px - goal  # (n, 2)
            r = aperture_norm(res, mats)  # |r|_M per point
            total = float(huber(r, delta).sum() / n + 0.5 * np.sum(reg * dz ** 2))
            if not want_jac:
                return total, None, None
            wt = np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-12))  # IRLS weights
            mj = np.einsum("nab,nbd->nad", mats * wt[:, None, None], jac)
            hess = jac.reshape(-1, jac.shape[2]).T @ mj.reshape(-1, jac.shape[2]) / n + np.diag(reg)
            grad = np.einsum("nad,na->d", mj, res) / n + reg * dz
            return total, hess, grad

        with timed("solve"):
            sv = sim.astype(np.float64).copy()
            cur = terms(x, sv, False)[0]
            mu = 1e-4
            for it in range(int(o.lm_iters if iters is None else iters)):
                _, hess, grad = terms(x, sv, True)
                improved = False
                for _ in range(6):
                    step = -np.linalg.solve(hess + mu * np.diag(np.diag(hess) + 1e-9), grad)
                    xn, sn = np.clip(x + step[:d], 0.0, 1.0), sv + step[d:]
                    cn = terms(xn, sn, False)[0]
                    if cn < cur:
                        gain = (cur - cn) / max(cur, 1e-12)
                        x, sv, cur, mu, improved = xn, sn, cn, max(mu / 3, 1e-7), True
                        break
                    mu *= 4
                if not improved or np.abs(step).max() < 1e-6 or gain < LM_FTOL:
                    break
            count("lm_iters", it + 1)
            out = u.copy()
            out[free] = x
            return out, sv

    # -- the fit -------------------------------------------------------------------------------------------
    def fit(self, target: np.ndarray, space: ControlSpace, render: RenderFn, budget: Budget,
            init: np.ndarray | None = None, progress: Callable[[Progress], None] | None = None,
            stop: threading.Event | None = None) -> FitResult:
        s = setup_for(self.ctx, space)
        o = self.options = self.given.at_resolution(max(s.camera["resolution"]))
        tracker = Tracker(render, budget, stop, progress)
        u0 = start_point(space, init)
        warm = bool(np.any(np.abs(u0 - space.neutral())[space.free] > 1e-9))
        min_gain = max(float(o.min_gain), float(o.warm_min_gain) if warm else 0.0)
        self._reuse = float(o.jac_reuse) if warm else 0.0  # a cold start keeps a fresh Jacobian each pass
        self._warm, self._full = warm, o.full(warm)
        if (why := tracker.exhausted()) is not None:
            return tracker.result(why)
        best = {"loss": np.inf}
        start_img = tracker.render([u0])  # the start's render: the reference of the target's colours
        # a colour grade of the whole frame is not the face's: the target in the start's colours, and every
        # view clipped where the grade clipped the target
        given = target
        a, fwd, bwd = dense_flow(s, start_img[0], target, o, full=self._full)
        target, self._bounds = match_colour(target, start_img[0], *onto(fwd, bwd, float(o.fb_tol or 1.5 * s.scale)))
        # no grade: the first pass's flow (the start unmoved, this target) is the one just measured
        self._start_flow = (start_img[0], target, a, fwd, bwd if o.fb_tol else None) if target is given else None
        goal = prepare(target)
        unused = list(start_img)  # the first view (the start, unmoved) is that render

        def view_of(u, sim):  # (view image as compared, its pixel loss): the render at u moved by the similarity
            first = unused and np.array_equal(u, u0) and not np.any(sim)
            (img,) = [unused.pop()] if first else tracker.render([u])
            tracker.iterations += 1
            with timed("loss"):
                view = clamp(moved := s.warp(img, sim), self._bounds)
                loss = pixel_loss(prepare(view), goal)
            tracker.offer(u, loss, moved)
            if loss < best["loss"]:  # the similarity of the best fit goes with it
                best["loss"], self.similarity = loss, sim
            return view, loss

        self.similarity, self._frame_sims = np.zeros(4), []
        why, aligned = self._descend(s, target, tracker, view_of, u0, np.zeros(4), min_gain, align=True, hold=not warm)
        if aligned is not None and tracker.exhausted() is None:
            # the flow followed little of the face: the motion may be too large for it. A second descent starts
            # from the image aligned onto the target; the better of the two (by pixel loss) is the fit
            why = self._descend(s, target, tracker, view_of, u0, aligned, min_gain, align=False, hold=False)[0]
        self._keep_start(s, tracker, target, goal, u0, start_img, warm)
        if tracker.best_image is not None:  # the loss reported: the fit's image against the frame as given
            tracker.best_loss = pixel_loss(prepare(tracker.best_image), prepare(given))
        return tracker.result(why)

    def _keep_start_fraction(self, s: FlowSetup) -> float:
        """`keep_start` as given, else 0 on the LBS model and CHANNEL_KEEP_START on a channel model."""
        if "keep_start" in self.given.model_fields_set or getattr(s, "kind", "lbs") == "lbs":
            return float(self.options.keep_start)
        return CHANNEL_KEEP_START

    def _keep_start(self, s: FlowSetup, tracker: Tracker, target: np.ndarray, goal: np.ndarray, u0: np.ndarray,
                    start_img: list, warm: bool) -> None:
        """From neutral, a fit lowering the start's loss by less than `keep_start` (flow_start) is the start."""
        self.start_gain = None
        if not start_img or tracker.best_u is None or tracker.best_image is None:
            return
        sims = [self.similarity, *self._frame_sims]
        self.start_gain, sim, image, view = start_candidate(s, start_img[0], tracker.best_image, target, goal, sims,
                                                            self._bounds, float(self.options.blur), warm)
        if not warm and self.start_gain < self._keep_start_fraction(s):
            tracker.best_u, tracker.best_image = np.array(u0, copy=True), image
            tracker.best_loss, self.similarity = pixel_loss(view, goal), sim

    def _frame(self, frame: np.ndarray | None, sim: np.ndarray) -> np.ndarray | None:
        """A bust's frame similarity (a head row, no static anchors in view; once measured it stays): the shift
        the solve points' flow agrees on, if at least `stab_min_px` (flow_frame.frame_shift)."""
        if frame is not None:
            return frame
        t = frame_shift(self._flow, self.options, float(self.options.stab_min_px))
        return None if t is None else sim + np.array([t[0], t[1], 0.0, 0.0])

    def _descend(self, s: FlowSetup, target: np.ndarray, tracker: Tracker, view_of, u0: np.ndarray,
                 sim0: np.ndarray, min_gain: float, align: bool, hold: bool) -> tuple[str, np.ndarray | None]:
        """Passes of flow + solve + render from (u0, sim0) (module docstring, steps 1-5) -> (why it stopped, and
        when `align` and the first flow followed less than `prealign` of the visible solve points, the ECC
        similarity of the start's image onto the target for a second descent). `hold`: a bust's frame shift,
        when the first flow measured it, is held in the solve (a cold start's first descent; in a video a
        shift of the face is more likely the head's: a head motion's GT lost 30% to a held shift)."""
        o, space = self.options, s.space
        cur, cur_sim = u0, sim0
        frame, held, aligned = None, False, None  # a whole-frame shift's similarity once measured; is it held
        cur_view, cur_loss = view_of(cur, cur_sim)
        pending = None  # a candidate to render (backtrack) instead of solving
        for k in range(int(o.passes)):
            if (why := tracker.exhausted()) is not None:
                return why, aligned
            if pending is None:
                with timed("correspond"):  # includes "flow"
                    (idx, goal_px, mats), rigid = self._correspondences(s, cur, cur_sim, cur_view, target)
                if align and k == 0 and o.prealign > 0 and len(idx) < o.prealign * max(self.last["visible"], 1):
                    aligned = align_rigid(s, cur_view, target, float(o.blur))
                if len(idx) < 3:
                    return "converged", aligned
                fit = anchor_fit(s, cur_sim, rigid, o, shift_first=s.has_head)
                stab = stabilise(s, cur_sim, fit, o)
                if s.has_head and rigid is None and o.similarity > 0:
                    was, frame = frame, self._frame(frame, cur_sim)
                    if was is None and frame is not None:  # held when the first flow measured it
                        held = hold and k == 0
                    if frame is not None and (held or was is None):  # else the solve moved S from there
                        stab = np.concatenate([frame[:2], cur_sim[2:]])
                elif not s.has_head and rigid is not None and len(rigid[0]) < 20 and o.similarity > 0:
                    frame = self._frame(frame, cur_sim)  # S is held: too few anchors in view to measure it,
                    if frame is not None:  # but a shift the whole face agrees on is the frame's
                        stab = np.concatenate([frame[:2], cur_sim[2:]])
                if k == 0:
                    self._frame_sims.append(np.array(stab, copy=True))
                args = dict(fixed_sim=rigid is not None, sim0=frame, hold_shift=held, iters=1 if k == 0 else None)
                new, new_sim = self._solve(s, cur, stab, u0, idx, goal_px, mats, **args)
                if s.has_head and not self._warm and head_is_noise(s, cur, new, s.solve_rows(o.face_tol),
                                                                   float(o.stab_min_px)):
                    new, new_sim = self._solve(s, cur, stab, u0, idx, goal_px, mats, hold_head=True,
                                               **{**args, "fixed_sim": True})  # the head and S held
                if (px := float(o.control_min_px)) > 0:  # rows moved by less than it from neutral: held there
                    rest, exact = space.neutral(), getattr(s, "kind", "lbs") != "lbs"  # a channel model: confirm
                    new, new_sim = hold_quiet(space.free, rest, (new, new_sim), lambda: self._last_jac, px, None if
                                              self._warm else lambda held: self._solve(s, cur, stab, u0, idx, goal_px,
                                                                                       mats, hold=held, **args), (
                        lambda r, un: exact_quiet(s, rest, un, r, s.solve_rows(o.face_tol), px)) if exact else None)
                moved = max(np.abs(new - cur)[space.free].max(initial=0.0), np.abs(new_sim[2:] - cur_sim[2:]).max(),
                            np.abs(new_sim[:2] - cur_sim[:2]).max() / s.scale_px)
                if moved < o.min_step:
                    return "converged", aligned
            else:
                (new, new_sim), pending = pending, None
            new_view, new_loss = view_of(new, new_sim)
            if new_loss < cur_loss:
                gain = (cur_loss - new_loss) / max(cur_loss, 1e-12)
                cur, cur_sim, cur_view, cur_loss = new, new_sim, new_view, new_loss
                if gain < min_gain:
                    tracker.report(pixel=tracker.best_loss, last=new_loss, **getattr(self, "last", {}))
                    return "converged", aligned
            else:  # worse: next try halfway back toward the best
                half, half_sim = 0.5 * (cur + new), 0.5 * (cur_sim + new_sim)
                if held and rigid is None:  # a held shift is not halved
                    half_sim = np.concatenate([frame[:2], half_sim[2:]])
                if np.abs(half - cur)[space.free].max(initial=0.0) < o.min_step and \
                        np.abs(half_sim - cur_sim).max() < o.min_step:
                    return "converged", aligned
                pending = (half, half_sim)
            tracker.report(pixel=tracker.best_loss, last=new_loss, **getattr(self, "last", {}))
        return "converged", aligned

