"""Method "flow": dense optical flow to the target, a robust Levenberg-Marquardt solve through the rig model,
render-in-the-loop refinement (issue 6, item 2; a first working version).

    Method(reg_dir=folder, passes=3).fit(target, space, render, budget, init=u0)

Needs the registration's rig model (`rig_model.npz` with registration.json `rig_model.exact` true): the method
receives only `space`, so the registration folder comes as the option `reg_dir` (fit.py / daemon.py pass it:
`method_options.setdefault("reg_dir", str(folder))`). Without it, or for a rig whose model is not exact, the
method refuses with ValueError (use "approximator").

Per fit, from u = init (default neutral), rendered first (so the result is never worse than init):

1. flow: the current render and the target go to gray, lightly blurred (`blur` sigma), and are normalised
   photometrically (mean / std over their non-background pixels, mapped to 128 + 48 z); OpenCV DIS dense flow
   from the render to the target, and back; a vertex whose forward-backward error exceeds
   `fb_tol` px (+ 5% of its motion) is dropped.
2. correspondences: the FACE vertices (those any free axis moves by > `face_tol` face heights, found once
   per rig model by setting each free axis to 0 and to 1 from neutral) that are VISIBLE at the current u:
   a point z-buffer of ALL vertices projected through the registered camera, on a grid of `vis_cell` px
   cells (3x3 cell neighbourhood); a vertex is visible when its depth is within `vis_depth` face heights of
   the frontmost there. Their pixels p (rig model, exact) give targets p + flow(p) (at most `max_points`,
   an even subsample). Aperture: each residual r_i is measured as |r_i|_M = sqrt(r^T M_i r) with M_i =
   T_i / (tr T_i + `aperture` * median tr T), T_i the structure tensor of the render at p_i (window
   `tensor_sigma`): textureless skin weighs ~0 (its flow is ~0 whatever the motion), an edge constrains only
   its normal direction (point-to-line), a corner both. Without it the sample rig stalls at ratio2d ~0.6.
3. solve: Levenberg-Marquardt on the free parameters (clipped to [0, 1]) of
       mean_i huber(|P_i(u) - target_i|_M, `huber` px) + `prior`/2 * sum (u - init)^2
   (prior toward the START point: neutral for a single frame, the previous fit for a warm start), the
   Jacobian by batched one-sided finite differences through the torch rig model, `lm_iters` iterations
   (IRLS weights for the Huber loss, renewed each iteration).
4. render the new estimate (1 render = 1 iteration of the Tracker), keep the best by pixel loss
   (imaging.prepare + pixel_loss); if it is worse than the best, the next try is halfway between (a
   backtrack); otherwise flow again from the new render. `passes` solves at most, or until the budget
   ends, or until a solve moves no parameter by more than `min_step` ("converged").

Setup per (reg_dir, controls) is cached in the process (rig model, face vertices): the first fit of a rig
pays it (sample rig: well under a second).

Limits (first version): no head motion, no shape keys, the solve trusts flow (damaged targets, lighting and
texture differences are only what normalisation and the forward-backward check catch), point z-buffer
visibility (sparse meshes can leak hidden vertices through gaps between cells).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rigfit_trainer.imaging import pixel_loss, prepare
from rigfit_trainer.methods.approximator import check_options, require_positive_int, start_point
from rigfit_trainer.methods.base import Budget, FitResult, Progress, RenderFn, Tracker
from rigfit_trainer.params import ControlSpace

DEFAULTS = {
    "reg_dir": None,  # the registration folder (rig_model.npz, registration.json): fit.py / daemon.py pass it
    "passes": 3,  # flow + solve + render rounds at most
    "lm_iters": 15,  # Levenberg-Marquardt iterations per solve (no renders)
    "huber": 1.0,  # px: robust loss threshold on the 2D reprojection residual
    "prior": 1e-2,  # px^2 per unit u^2: pull of each free parameter toward the start point
    "blur": 1.5,  # Gaussian sigma (px) before flow; 0: none
    "dis_preset": "medium",  # OpenCV DIS preset: ultrafast, fast, medium
    "fb_tol": 1.5,  # px: forward-backward flow consistency tolerance (0 or None: no check)
    "vis_cell": 3,  # px: z-buffer cell size for vertex visibility
    "vis_depth": 0.02,  # face heights: depth tolerance behind the frontmost vertex of a cell neighbourhood
    "face_tol": 1e-4,  # face heights: a vertex that a free axis moves by more is a face vertex
    "min_step": 1e-3,  # a solve moving no parameter by more than this ends the fit ("converged")
    "fd_step": 1e-4,  # finite-difference step in u
    "max_points": 1500,  # correspondences per solve at most (an even subsample of the valid ones)
    "aperture": 1.0,  # structure-tensor weighting of the residual (x its median trace); 0: plain 2D residual
    "tensor_sigma": 2.0,  # px: structure tensor window
}
PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}  # cv2.DISOPTICAL_FLOW_PRESET_*
_CACHE: dict = {}  # (reg_dir, npz mtime, control names) -> _Setup


class _Setup:
    """Per rig model and control space: the torch rig model, face vertex rows, camera, background, face height."""

    def __init__(self, reg_dir: Path, space: ControlSpace):
        import torch

        from rigfit_proto.registration import Registration
        from rigfit_proto.rig_model import RigModel
        from rigfit_trainer.rig_model import TorchRigModel

        reg = Registration.load(reg_dir)
        self.camera = reg.camera.model_dump()
        self.background = np.asarray(reg.render.background, np.float64) * 255.0
        model = RigModel.load(reg_dir)
        self.full = TorchRigModel(model, space, camera=self.camera)
        free = np.argwhere(space.free)
        with torch.no_grad():
            rest = self.full(torch.as_tensor(space.neutral()[None])).numpy()[0]
            ext = rest.max(0) - rest.min(0)
            moved = np.zeros(len(rest))
            for a in range(0, len(free), 16):  # each free axis to 0 and to 1, 32 poses a batch
                us = []
                for c, k in free[a:a + 16]:
                    for end in (0.0, 1.0):
                        u = space.neutral()
                        u[c, k] = end
                        us.append(u)
                w = self.full(torch.as_tensor(np.stack(us))).numpy()
                moved = np.maximum(moved, np.linalg.norm(w - rest, axis=2).max(0))
        # face height: the vertical extent of the moving vertices (fallback: of the whole mesh)
        rough = moved > 1e-6 * float(ext.max())
        pts = rest[rough] if rough.sum() > 3 else rest
        self.face_height = float(max(np.ptp(pts[:, 2]), np.ptp(pts, axis=0).max(), 1e-9))
        self._moved = moved
        self.space = space

    def rows(self, tol: float) -> np.ndarray:
        return np.flatnonzero(self._moved > tol * self.face_height)

    def face_rows(self, tol: float) -> np.ndarray:
        """Rows of the vertices some control moves by more than tol face heights (ValueError if none)."""
        rows = self.rows(tol)
        if not len(rows):
            raise ValueError("method flow: no control moves any vertex (no face vertices)")
        return rows

    def pixels(self, us: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """u (B, C, 6) -> pixels (B, n, 2) of the vertex rows `rows` (no shape keys, no gradient)."""
        import torch

        with torch.no_grad():
            return self.full.project(self.full(torch.as_tensor(us, dtype=self.full.dtype), rows=rows)).numpy()

    def depth(self, world: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N,) distance in front of the camera (ORTHO and PERSP)."""
        m = np.asarray(self.camera["matrix_world"], np.float64)
        return -((world - m[:3, 3]) @ m[:3, :3])[:, 2]


def setup_for(reg_dir, space: ControlSpace) -> _Setup:
    """The cached _Setup of a registration folder, after checking it has an exact rig model (ValueError)."""
    if reg_dir is None:
        raise ValueError("method flow needs an exact rig model and the registration folder: pass the option "
                         "reg_dir (or use approximator)")
    from rigfit_proto.registration import Registration
    from rigfit_proto.rig_model import FILENAME, RigModelError

    folder = Path(reg_dir)
    reg = Registration.load(folder)
    npz = folder / FILENAME
    rm = reg.rig_model
    if rm is None or not rm.exact or not npz.is_file():
        why = ("registration.json has no rig_model (register again)" if rm is None else
               f"rig_model.exact is false ({rm.reason or 'max error ' + format(rm.max_error, '.2g') + ' m'})"
               if not rm.exact else f"{npz} is missing (register again)")
        raise ValueError(f"method flow needs an exact rig model (rig_model.npz and registration.json "
                         f"rig_model.exact): {why}: use approximator")
    key = (str(folder.resolve()), npz.stat().st_mtime_ns, tuple(space.names),
           space.lo.tobytes(), space.hi.tobytes())
    if key not in _CACHE:
        if len(_CACHE) > 4:
            _CACHE.clear()
        try:
            _CACHE[key] = _Setup(folder, space)
        except RigModelError as e:
            raise ValueError(f"method flow needs an exact rig model: {e}: use approximator") from None
    return _CACHE[key]


def _normalised_gray(img: np.ndarray, background: np.ndarray, blur: float) -> np.ndarray:
    """uint8 gray, blurred, mean / std normalised over the pixels that are not the background colour."""
    import cv2

    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    if blur and blur > 0:
        g = cv2.GaussianBlur(g, (0, 0), float(blur))
    mask = np.abs(img.astype(np.float32) - background[None, None, :].astype(np.float32)).max(axis=2) > 6
    if mask.sum() < 64:
        mask = np.ones(g.shape, bool)
    m, s = float(g[mask].mean()), float(g[mask].std())
    return np.clip(128.0 + 48.0 * (g - m) / max(s, 1e-3), 0, 255).astype(np.uint8)


def _sample(field: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 2) of an (H, W, 2) field at pixel positions px (N, 2) (x, y; pixel centres at +0.5)."""
    import cv2

    mx = (px[:, 0] - 0.5).astype(np.float32).reshape(-1, 1)
    my = (px[:, 1] - 0.5).astype(np.float32).reshape(-1, 1)
    return cv2.remap(field, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 2)


def visible(px: np.ndarray, depth: np.ndarray, shape: tuple[int, int], cell: float, tol: float) -> np.ndarray:
    """(N,) bool: the point is inside the image and within `tol` of the frontmost depth in its 3x3 cell block."""
    h, w = shape
    gx, gy = int(np.ceil(w / cell)) + 2, int(np.ceil(h / cell)) + 2
    cx = np.floor(px[:, 0] / cell).astype(np.int64) + 1
    cy = np.floor(px[:, 1] / cell).astype(np.int64) + 1
    inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h) & (depth > 0)
    zb = np.full((gy, gx), np.inf)
    np.minimum.at(zb, (cy[inside], cx[inside]), depth[inside])
    pad = np.pad(zb, 1, constant_values=np.inf)
    front = np.min([pad[1 + dy:1 + dy + gy, 1 + dx:1 + dx + gx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    ok = np.zeros(len(px), bool)
    ok[inside] = depth[inside] <= front[cy[inside], cx[inside]] + tol
    return ok


class Method:
    """Dense flow + robust LM through the rig model + render-in-the-loop refinement (module docstring)."""

    name = "flow"

    def __init__(self, **options):
        self.options = check_options(options, DEFAULTS)
        o = self.options
        require_positive_int(o, "passes", "lm_iters")
        if o["dis_preset"] not in PRESETS:
            raise ValueError(f"dis_preset must be one of {', '.join(PRESETS)}, got {o['dis_preset']!r}")
        if int(o["max_points"]) != o["max_points"] or o["max_points"] < 3:
            raise ValueError(f"max_points must be an integer >= 3, got {o['max_points']!r}")
        for k in ("huber", "vis_cell", "vis_depth", "fd_step"):
            if not o[k] > 0:
                raise ValueError(f"{k} must be > 0, got {o[k]!r}")
        for k in ("prior", "blur", "aperture", "tensor_sigma", "face_tol", "min_step"):
            if not o[k] >= 0:
                raise ValueError(f"{k} must be >= 0, got {o[k]!r}")
        if o["fb_tol"] is not None and o["fb_tol"] < 0:
            raise ValueError(f"fb_tol must be >= 0 or None, got {o['fb_tol']!r}")

    # -- one flow + solve -------------------------------------------------------------------------------
    def _correspondences(self, s: _Setup, u: np.ndarray, img: np.ndarray, target: np.ndarray):
        """(indices into the face rows of the visible face vertices with a consistent flow, their target
        pixels (n, 2), their aperture weights M (n, 2, 2))."""
        import cv2
        import torch

        o = self.options
        rows = s.face_rows(o["face_tol"])
        with torch.no_grad():
            world = s.full(torch.as_tensor(u[None]))[0]
            px_all = s.full.project(world).numpy()
        vis = visible(px_all, s.depth(world.numpy()), img.shape[:2], float(o["vis_cell"]),
                      o["vis_depth"] * s.face_height)[rows]
        a = _normalised_gray(img, s.background, o["blur"])
        b = _normalised_gray(target, s.background, o["blur"])
        dis = cv2.DISOpticalFlow_create(PRESETS[o["dis_preset"]])
        fwd = dis.calc(a, b, None)
        p = px_all[rows]
        f = _sample(fwd, p)
        ok = vis & np.isfinite(f).all(axis=1)
        if o["fb_tol"]:
            bwd = dis.calc(b, a, None)
            back = _sample(bwd, p + f)
            err = np.linalg.norm(f + back, axis=1)
            ok &= err <= o["fb_tol"] + 0.05 * np.linalg.norm(f, axis=1)
        # aperture: the structure tensor of the render at p; textureless points weigh ~0, edges constrain
        # only their normal direction (point-to-line), corners both
        g = a.astype(np.float32) / 255.0
        ix, iy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        sig = float(o["tensor_sigma"])
        txx, txy, tyy = (cv2.GaussianBlur(t, (0, 0), sig) for t in (ix * ix, ix * iy, iy * iy))
        t1 = _sample(np.dstack([txx, tyy]), p)
        t2 = _sample(np.dstack([txy, txy]), p)[:, 0]
        tens = np.stack([np.stack([t1[:, 0], t2], -1), np.stack([t2, t1[:, 1]], -1)], -2)  # (N, 2, 2)
        tr = t1.sum(axis=1)
        ok &= tr > 1e-12
        idx = np.flatnonzero(ok)
        if len(idx) > o["max_points"]:
            idx = idx[np.linspace(0, len(idx) - 1, int(o["max_points"])).round().astype(np.int64)]
        if o["aperture"] and len(idx):
            c = float(np.median(tr[idx])) * float(o["aperture"])
            mats = tens[idx] / (tr[idx] + c)[:, None, None]
        else:
            mats = np.broadcast_to(np.eye(2), (len(idx), 2, 2)).copy()
        self.last = {"points": len(idx), "visible": int(vis.sum())}
        return idx, (p + f)[idx], mats

    def _solve(self, s: _Setup, u: np.ndarray, u0: np.ndarray, idx: np.ndarray, goal_px: np.ndarray,
               mats: np.ndarray) -> np.ndarray:
        """Levenberg-Marquardt (Huber IRLS, prior toward u0) on the free parameters; returns the new u."""
        o = self.options
        sel = s.face_rows(o["face_tol"])[idx]
        free = s.space.free
        fi = np.argwhere(free)
        x0 = u0[free].astype(np.float64)
        x = u[free].astype(np.float64)
        d = len(x)
        n = max(len(idx), 1)
        lam, h, delta = float(o["prior"]), float(o["fd_step"]), float(o["huber"])

        def pixels(xs: np.ndarray) -> np.ndarray:  # (B, D) -> (B, n, 2) pixels of the selected vertices
            us = np.repeat(u[None], len(xs), axis=0)
            us[:, fi[:, 0], fi[:, 1]] = xs
            return s.pixels(us, sel)

        def rnorm(res: np.ndarray) -> np.ndarray:  # sqrt(r^T M r) per point
            return np.sqrt(np.maximum(np.einsum("na,nab,nb->n", res, mats, res), 0.0))

        def cost(px: np.ndarray, xv: np.ndarray) -> float:
            r = rnorm(px - goal_px)
            rho = np.where(r <= delta, 0.5 * r * r, delta * (r - 0.5 * delta))
            return float(rho.sum() / n + 0.5 * lam * np.sum((xv - x0) ** 2))

        px = pixels(x[None])[0]
        c = cost(px, x)
        mu = 1e-3
        for _ in range(int(o["lm_iters"])):
            sign = np.where(x < 0.5, 1.0, -1.0)  # one-sided differences into the box
            xs = x[None] + np.diag(sign * h)
            jac = (pixels(xs) - px[None]) / (sign * h)[:, None, None]  # (D, n, 2)
            jac = jac.transpose(1, 2, 0)  # (n, 2, D)
            res = (px - goal_px)  # (n, 2)
            r = rnorm(res)
            wm = mats * np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-12))[:, None, None]
            mj = np.einsum("nab,nbd->nad", wm, jac)
            a = np.einsum("nad,nae->de", jac, mj) / n + lam * np.eye(d)
            g = np.einsum("nad,na->d", mj, res) / n + lam * (x - x0)
            improved = False
            for _ in range(8):
                step = -np.linalg.solve(a + mu * np.diag(np.diag(a) + 1e-9), g)
                xn = np.clip(x + step, 0.0, 1.0)
                pn = pixels(xn[None])[0]
                cn = cost(pn, xn)
                if cn < c:
                    x, px, c, mu, improved = xn, pn, cn, max(mu / 3, 1e-7), True
                    break
                mu *= 4
            if not improved or np.abs(step).max() < 1e-6:
                break
        out = u.copy()
        out[free] = x
        return out

    # -- the fit -------------------------------------------------------------------------------------------
    def fit(self, target: np.ndarray, space: ControlSpace, render: RenderFn, budget: Budget,
            init: np.ndarray | None = None, progress: Callable[[Progress], None] | None = None,
            stop: threading.Event | None = None) -> FitResult:
        o = self.options
        s = setup_for(o["reg_dir"], space)
        goal = prepare(target)
        tracker = Tracker(render, budget, stop, progress)
        u0 = start_point(space, init)
        if (why := tracker.exhausted()) is not None:
            return tracker.result(why)
        imgs = tracker.render([u0])
        tracker.iterations += 1
        cur, cur_img = u0, imgs[0]
        cur_loss = pixel_loss(prepare(cur_img), goal)
        tracker.offer(cur, cur_loss)
        pending = None  # a candidate to render (backtrack) instead of solving
        for _ in range(int(o["passes"])):
            if (why := tracker.exhausted()) is not None:
                return tracker.result(why)
            if pending is None:
                idx, goal_px, mats = self._correspondences(s, cur, cur_img, target)
                if len(idx) < 3:
                    return tracker.result("converged")
                new = self._solve(s, cur, u0, idx, goal_px, mats)
                if np.abs(new - cur)[space.free].max(initial=0.0) < o["min_step"]:
                    return tracker.result("converged")
            else:
                new, pending = pending, None
            (new_img,) = tracker.render([new])
            tracker.iterations += 1
            new_loss = pixel_loss(prepare(new_img), goal)
            tracker.offer(new, new_loss)
            if new_loss < cur_loss:
                cur, cur_img, cur_loss = new, new_img, new_loss
            else:  # worse: next try halfway back toward the best
                half = 0.5 * (cur + new)
                if np.abs(half - cur)[space.free].max(initial=0.0) < o["min_step"]:
                    return tracker.result("converged")
                pending = half
            tracker.report(pixel=cur_loss, last=new_loss, **getattr(self, "last", {}))
        return tracker.result("converged")
