"""Method flow's per-rig setup (cached per registration folder and control space) and its image-space helpers.

`setup_for(ctx, space)` checks the registration (a methods.base.RegContext) has a rig model flow can use, the
exact LBS model or an approximate one (rig_model.kind: the LBS model itself, or the channel model) (ValueError otherwise, naming what to do), and returns a
FlowSetup: the torch model of the space (rig_model.TorchRigModel or channel_model.TorchChannelModel), the face vertices (some facial control
moves them), the rigid ones (no facial control moves them: what the 2D stabilisation is measured on), the
static ones (not the head either: the body, the camera's anchor when the head is fitted), the face height,
and the similarity's centre and scale in pixels. Helpers: `apply_similarity`, `sample_field` (bilinear
samples of a flow field at vertex pixels), `visible` (a point z-buffer), `normalised_gray` (what the flow
compares), `align_rigid` (ECC alignment of two images, for motions too large for the flow).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rigfit_trainer.methods.flow_options import REFERENCE_PX
from rigfit_trainer.params import ControlSpace
from rigfit_trainer.timing import timed

_CACHE: dict = {}  # (reg_dir, npz mtime, camera, control names) -> FlowSetup


class FlowSetup:
    """Per rig model and control space: the torch rig model, face vertex rows, camera, face height."""

    def __init__(self, reg, reg_dir: Path, space: ControlSpace, kind: str = "lbs"):
        import torch

        self.camera = reg.camera.model_dump()
        self.scale = max(self.camera["resolution"]) / REFERENCE_PX  # pixel lengths of a 256-pixel frame x this
        if kind == "lbs":
            from rigfit_proto.rig_model import RigModel
            from rigfit_trainer.rig_model import TorchRigModel

            self.full = TorchRigModel(RigModel.load(reg_dir), space, camera=self.camera)
        else:  # a control rig: the channel model fitted at registration
            from rigfit_proto.channel_model import ChannelModel
            from rigfit_trainer.channel_model import TorchChannelModel

            self.full = TorchChannelModel(ChannelModel.load(reg_dir), space, camera=self.camera)
        self.kind = kind
        self.space = space
        free = np.argwhere(space.free)
        head = getattr(space, "head_row", None)
        self.has_head = head is not None
        on_head = free[:, 0] == head if head is not None else np.zeros(len(free), bool)
        with torch.no_grad():
            rest = self.full(torch.as_tensor(space.neutral()[None])).numpy()[0]
        ext = rest.max(0) - rest.min(0)
        moved = self._max_motion(rest, free[~on_head])  # face / rigid: by the facial controls alone
        # what the head row moves too (with one): vertices neither moves are the body, the camera's anchor
        moved_all = np.maximum(moved, self._max_motion(rest, free[on_head]))
        # face height: the vertical extent of the moving vertices (fallback: of the whole mesh)
        rough = moved > 1e-6 * float(ext.max())
        pts = rest[rough] if rough.sum() > 3 else rest
        self.face_height = float(max(np.ptp(pts[:, 2]), np.ptp(pts, axis=0).max(), 1e-9))
        self._moved = moved
        # the head's rigid vertices (no control moves them): what the similarity (stabilisation) is measured on
        self.rigid = np.flatnonzero(moved <= 1e-6 * float(ext.max()))
        # with a head row: the vertices the head does not move either (neck, shoulders): a 2D shift of them is
        # the deepfake's camera / crop, not the head
        self.static = np.flatnonzero(moved_all <= 1e-6 * float(ext.max()))
        # the similarity's centre and scale: the neutral face's pixel centroid and extent
        face_px = self.full.project(torch.as_tensor(pts)[None]).numpy()[0]
        self.centre = face_px.mean(axis=0)
        self.scale_px = float(max(np.ptp(face_px, axis=0).max(), 1.0))

    def _max_motion(self, rest: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """(V,) each vertex's largest displacement from `rest` when one of `axes` ((n, 2) rows of (control,
        channel)) goes alone to 0 and to 1 (32 poses a batch)."""
        import torch

        moved = np.zeros(len(rest))
        for a in range(0, len(axes), 16):
            us = []
            for c, k in axes[a:a + 16]:
                for end in (0.0, 1.0):
                    u = self.space.neutral()
                    u[c, k] = end
                    us.append(u)
            with torch.no_grad():
                w = self.full(torch.as_tensor(np.stack(us))).numpy()
            moved = np.maximum(moved, np.linalg.norm(w - rest, axis=2).max(0))
        return moved

    def warp(self, img: np.ndarray, sim: np.ndarray) -> np.ndarray:
        """The image moved by the similarity (apply_similarity); uncovered pixels repeat the frame's edge (a body
        cut by the frame's border goes on past it, as it does in a shifted deepfake frame; a background colour
        fill there made an edge whose flow pulled the anchors of the stabilisation: docs/fitting.md)."""
        import cv2

        if not np.any(sim):
            return img
        a, b = 1.0 + sim[2], sim[3]
        lin = np.array([[a, -b], [b, a]])
        off = self.centre + sim[:2] - lin @ self.centre  # p' = lin p + off, pixel centres at +0.5
        off_cv = lin @ np.array([0.5, 0.5]) + off - 0.5  # the same map in cv2's coordinates (centres at 0)
        m = np.hstack([lin, off_cv[:, None]]).astype(np.float64)
        h, w = img.shape[:2]
        return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def rows(self, tol: float) -> np.ndarray:
        return np.flatnonzero(self._moved > tol * self.face_height)

    def solve_rows(self, tol: float) -> np.ndarray:
        """The rows the solve uses: the face rows, and with a head row in the space also the rigid ones (the
        skull's flow is what constrains the head)."""
        rows = self.face_rows(tol)
        return np.union1d(rows, self.rigid) if self.has_head else rows

    def face_rows(self, tol: float) -> np.ndarray:
        """Rows of the vertices some control moves by more than tol face heights (ValueError if none)."""
        rows = self.rows(tol)
        if not len(rows):
            raise ValueError("method flow: no control moves any vertex (no face vertices)")
        return rows

    def pixels(self, us: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """u (B, C, 6) -> pixels (B, n, 2) of the vertex rows `rows` (shape-key rows of u included; no gradient)."""
        import torch

        with torch.no_grad():
            return self.full.project(self.full(torch.as_tensor(us, dtype=self.full.dtype), rows=rows)).numpy()

    def depth(self, world: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N,) distance in front of the camera (ORTHO and PERSP)."""
        m = np.asarray(self.camera["matrix_world"], np.float64)
        return -((world - m[:3, 3]) @ m[:3, :3])[:, 2]


def setup_for(ctx, space: ControlSpace) -> FlowSetup:
    """The cached FlowSetup of a registration context, after checking it has a rig model flow can use
    (ValueError otherwise): the LBS model (rig_model.npz: rig_model.exact, or rig_model.kind "lbs"), or the
    channel model (channel_model.npz, rig_model.kind "linear" or "quadratic")."""
    if ctx is None:
        raise ValueError("method flow needs a rig model and the registration context it comes with "
                         "(RegContext; or use approximator)")
    from rigfit_proto.channel_model import FILENAME as CHANNEL_FILE
    from rigfit_proto.channel_model import ChannelModelError
    from rigfit_proto.rig_model import FILENAME, RigModelError

    folder = Path(ctx.folder)
    rm = ctx.rig_model
    kind = rm.fit_model if rm is not None else None
    npz = folder / (CHANNEL_FILE if kind in ("linear", "quadratic") else FILENAME)
    if kind is None or not npz.is_file():
        why = ("registration.json has no rig_model (register again)" if rm is None else
               f"rig_model.exact is false ({rm.reason or 'max error ' + format(rm.max_error, '.2g') + ' m'})"
               if kind is None else f"{npz.name} is missing (register again)")
        raise ValueError(f"method flow needs an exact rig model (rig_model.npz and registration.json "
                         f"rig_model.exact) or an approximate one (rig_model.kind): {why}: use approximator")
    camera = json.dumps(ctx.registration.camera.model_dump(), sort_keys=True)  # pixels follow the camera
    key = (str(folder.resolve()), kind, npz.stat().st_mtime_ns, camera, tuple(space.names),
           space.lo.tobytes(), space.hi.tobytes(), np.asarray(getattr(space, "key_neutral", ())).tobytes())
    if key not in _CACHE:
        if len(_CACHE) > 4:
            _CACHE.clear()
        try:
            with timed("setup"):
                _CACHE[key] = FlowSetup(ctx.registration, folder, space, kind)
        except (RigModelError, ChannelModelError) as e:
            raise ValueError(f"method flow needs a readable rig model: {e}: use approximator") from None
    return _CACHE[key]


def apply_similarity(sim: np.ndarray, pts: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) moved by the 2D similarity sim = (tx, ty, a, b): c + t + [[1+a, -b], [b, 1+a]] (p - c)."""
    rel = pts - centre
    a, b = 1.0 + sim[2], sim[3]
    return centre + sim[:2] + np.stack([a * rel[:, 0] - b * rel[:, 1], b * rel[:, 0] + a * rel[:, 1]], 1)


def similarity_jacobian(rel: np.ndarray) -> np.ndarray:
    """(n, 2, 4) derivative of apply_similarity's pixels by (tx, ty, a, b) at pixels `rel` (n, 2) about the centre."""
    one, zero = np.ones(len(rel)), np.zeros(len(rel))
    return np.stack([np.stack([one, zero, rel[:, 0], -rel[:, 1]], 1),
                     np.stack([zero, one, rel[:, 1], rel[:, 0]], 1)], 1)


def aperture_norm(res: np.ndarray, mats: np.ndarray) -> np.ndarray:
    """(n,) |r|_M = sqrt(r^T M r) of residuals res (n, 2) under the aperture metrics mats (n, 2, 2)."""
    return np.sqrt(np.maximum(np.einsum("na,nab,nb->n", res, mats, res), 0.0))


def huber(r: np.ndarray, delta: float) -> np.ndarray:
    """Huber's loss of residual lengths r: quadratic up to `delta`, linear beyond."""
    return np.where(r <= delta, 0.5 * r * r, delta * (r - 0.5 * delta))


def sample_field(field: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 2) of an (H, W, 2) field at pixel positions px (N, 2) (x, y; pixel centres at +0.5)."""
    import cv2

    mx = (px[:, 0] - 0.5).astype(np.float32).reshape(-1, 1)
    my = (px[:, 1] - 0.5).astype(np.float32).reshape(-1, 1)
    out = cv2.remap(field, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(px), field.shape[2] if field.ndim == 3 else 1)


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


def normalised_gray(img: np.ndarray, blur: float) -> np.ndarray:
    """uint8 gray, blurred, mean / std normalised over the whole frame (invariant to a global gain and offset,
    the colour / brightness damage of a deepfake: background pixels shift with the face, so they count)."""
    import cv2

    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    if blur and blur > 0:
        g = cv2.GaussianBlur(g, (0, 0), float(blur))
    m, s = float(g.mean()), float(g.std())
    return np.clip(128.0 + 48.0 * (g - m) / max(s, 1e-3), 0, 255).astype(np.uint8)


def dense_flow(s: FlowSetup, view: np.ndarray, target: np.ndarray, o, back: bool = True,
               full: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """OpenCV's DIS flow between the view and the target as the flow options `o` (blur, preset) prepare them,
    down to the preset's finest scale (`full`: to full resolution; the medium preset stops at half), as many
    octaves coarser as the frame is larger than 256 pixels (the preset's patches are of a 256-pixel frame) ->
    (the view's normalised gray, (H, W, 2) flow view -> target, and target -> view when `back`, else None)."""
    import cv2

    with timed("flow"):
        a, b = normalised_gray(view, o.blur), normalised_gray(target, o.blur)
        dis = cv2.DISOpticalFlow_create(o.preset)
        finest = 0 if full else dis.getFinestScale()
        if (octaves := int(round(np.log2(s.scale)))) or full:
            dis.setFinestScale(max(0, finest + octaves))
        return a, dis.calc(a, b, None), dis.calc(b, a, None) if back else None


def onto(fwd: np.ndarray, bwd: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The target moved onto the view by their dense flow (dense_flow): ((H, W, 2) float32 cv2.remap
    coordinates into the target, (H, W) bool where the flow back agrees within `tol` px)."""
    import cv2

    h, w = fwd.shape[:2]
    coords = np.dstack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))) + fwd
    back = cv2.remap(bwd, coords, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return coords, np.linalg.norm(fwd + back, axis=2) <= tol


def align_rigid(s: FlowSetup, view: np.ndarray, target: np.ndarray, blur: float) -> np.ndarray | None:
    """A rigid 2D motion (translation and rotation, as a similarity about s.centre) that moves the view onto
    the target, by ECC on a pyramid: for motions too large for the flow to follow. None if ECC fails. The blur
    floor and the pyramid levels are of a 256-pixel frame (x s.scale)."""
    with timed("align"):
        return _align_rigid(s, view, target, blur)


def refine_shift(s: FlowSetup, view: np.ndarray, target: np.ndarray, blur: float) -> np.ndarray | None:
    """The sub-pixel translation (as a similarity's (tx, ty, 0, 0)) that moves the view onto the target, by ECC
    at full resolution: what is left of a whole-frame shift once a similarity has taken most of it. None if
    ECC fails."""
    with timed("align"):
        return _align_rigid(s, view, target, blur, translation=True)


def _align_rigid(s: FlowSetup, view: np.ndarray, target: np.ndarray, blur: float,
                 translation: bool = False) -> np.ndarray | None:
    import cv2

    a = normalised_gray(view, max(blur, 2.0 * s.scale)).astype(np.float32)
    b = normalised_gray(target, max(blur, 2.0 * s.scale)).astype(np.float32)
    warp = np.eye(2, 3, dtype=np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-4)
    motion, levels = (cv2.MOTION_TRANSLATION, (1,)) if translation else (cv2.MOTION_EUCLIDEAN, (4, 2, 1))
    try:
        for level in sorted({max(1.0, lv * s.scale) for lv in levels}, reverse=True):  # coarse to fine
            sa, sb = (cv2.resize(x, None, fx=1 / level, fy=1 / level, interpolation=cv2.INTER_AREA) for x in (a, b))
            w = warp.copy()
            w[:, 2] /= level
            _, w = cv2.findTransformECC(sa, sb, w, motion, crit, None, 5)
            warp = w.copy()
            warp[:, 2] *= level
    except cv2.error:
        return None
    r, t = warp[:, :2].astype(np.float64), warp[:, 2].astype(np.float64)  # target(x') = view(x): x' = r x + t
    c = np.asarray(s.centre, np.float64)
    shift = t + r @ c - c
    return np.array([shift[0], shift[1], r[0, 0] - 1.0, r[1, 0]])

