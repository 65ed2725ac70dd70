"""Fitting views for bench/fit.py --view (not a test): the fit sees the target through another camera than the
registration's, to measure which view fits best (docs/fitting.md, "The fitting view").

A view spec is `full:R` (the registration's framing at R x R pixels) or `face:R` (a square crop around the
face's image box, MARGIN times its larger side, at R x R pixels; the face's box: the pixels that some control
moves, from the registration's impact maps). A view is a folder holding
the registration's scene.blend and a registration.json whose orthographic camera is moved and narrowed to the
view; the target frame is resampled into it by the affine map between the two cameras' pixels, edges
repeated. Everything else of the registration (controls, rig model) is unchanged, so poses fitted in the view
are scored on the registration's own camera. Flow's pixel options keep their meaning in the registration's
frame (`method_options`): a fit at R pixels scales them by R / 256 itself; a crop's magnification on top of
that is applied here.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from PIL import Image

MARGIN = 1.6  # the face crop's side / the face vertices' larger image extent (room for head motion)


class View(NamedTuple):
    folder: Path  # registration.json with the view's camera + scene.blend
    camera: dict  # the view's camera (registration.json's form)
    affine: np.ndarray  # (2, 3) registration pixels -> view pixels, (0, 0) the top-left corner


def parse(spec: str) -> tuple[str, int]:
    kind, _, size = spec.partition(":")
    if kind not in ("full", "face") or not size.isdigit() or not 32 <= int(size) <= 2048:
        raise ValueError(f"view {spec!r}: full:R or face:R with R pixels in 32-2048")
    return kind, int(size)


def face_box(reg_dir: Path) -> np.ndarray:
    """(2, 2) [[x0, y0], [x1, y1]] registration pixels (corner origin) that the impact maps mark as moved
    (above 5% of their strongest value); the whole frame if there are none."""
    acc = None
    for f in sorted((reg_dir / "impact").rglob("*.png")):
        a = np.asarray(Image.open(f), np.float32)  # 16-bit weights (convert("L") would clip them at 255)
        a = a if a.ndim == 2 else a[..., :3].max(axis=-1)
        acc = a if acc is None else np.maximum(acc, a)
    if acc is None or acc.max() <= 0:
        w, h = json.loads((reg_dir / "registration.json").read_text())["camera"]["resolution"]
        return np.array([[0.0, 0.0], [w, h]])
    ys, xs = np.nonzero(acc > 0.05 * acc.max())
    return np.array([[xs.min(), ys.min()], [xs.max() + 1.0, ys.max() + 1.0]])


def view_camera(camera: dict, spec: str, box: np.ndarray) -> tuple[dict, np.ndarray]:
    """(the view's camera, (2, 3) affine from registration pixels to view pixels, both with (0, 0) the top-left
    corner). camera: registration.json's (ORTHO); box: face_box's."""
    if camera["type"] != "ORTHO":
        raise ValueError("views need an orthographic registration camera")
    kind, size = parse(spec)
    w, h = camera["resolution"]
    if kind == "full":
        cx, cy, side = w / 2, h / 2, float(max(w, h))
    else:  # kept inside the frame where it fits: the target has nothing to show beyond its edge
        lo, hi = box
        (cx, cy), side = (lo + hi) / 2, min(float(max(hi - lo)) * MARGIN, float(min(w, h)))
        cx, cy = np.clip(cx, side / 2, w - side / 2), np.clip(cy, side / 2, h - side / 2)
    s = camera["ortho_scale"] / max(w, h)  # metres per registration pixel
    m = np.asarray(camera["matrix_world"], np.float64)
    m[:3, 3] += m[:3, 0] * (cx - w / 2) * s + m[:3, 1] * (h / 2 - cy) * s
    k = size / side
    affine = np.array([[k, 0.0, -k * (cx - side / 2)], [0.0, k, -k * (cy - side / 2)]])
    view = {**camera, "matrix_world": m.tolist(), "ortho_scale": side * s, "resolution": [size, size]}
    return view, affine


def make_view(reg_dir: Path, spec: str, out: Path) -> View:
    """The view in folder `out` (registration.json + a link to scene.blend)."""
    doc = json.loads((reg_dir / "registration.json").read_text())
    camera, affine = view_camera(doc["camera"], spec, face_box(reg_dir))
    out.mkdir(parents=True, exist_ok=True)
    (out / "registration.json").write_text(json.dumps({**doc, "camera": camera}))
    blend, source = out / "scene.blend", reg_dir / "scene.blend"
    if not (blend.exists() and os.path.samefile(blend, source)):  # a registration made again: link anew
        blend.unlink(missing_ok=True)
        try:
            os.link(source, blend)
        except OSError:  # another file system
            shutil.copy2(source, blend)
    return View(out, camera, affine)


def method_options(method: str, options: dict, affine: np.ndarray, camera: dict, reg_size: int) -> dict:
    """`options` for a fit in the view: flow's pixel options (and prior) scaled by the view's magnification
    beyond its resolution (affine[0, 0] view pixels per registration pixel, over camera size / reg_size)."""
    k = float(affine[0, 0]) * reg_size / max(camera["resolution"])
    if method != "flow" or abs(k - 1.0) < 1e-9:
        return options
    from rigfit_trainer.methods.flow_options import REFERENCE_PX, FlowOptions

    given = FlowOptions.parse(options)
    scaled = given.at_resolution(k * REFERENCE_PX)
    return {**options, **{n: v for n, v in scaled.model_dump().items() if v != getattr(given, n)}}


def to_view(img: np.ndarray, affine: np.ndarray, camera: dict) -> np.ndarray:
    """(H, W, 3) frame in registration pixels -> the same seen in the view (bilinear, edges repeated)."""
    a = affine.copy()
    a[:, 2] += 0.5 * (a[0, 0] - 1.0)  # corner-origin pixels -> cv2's centre-origin pixels
    if a[0, 0] < 1.0:  # shrinking by f = 1/k: low-pass first (sigma 0.5 sqrt(f^2 - 1), the usual anti-alias)
        img = cv2.GaussianBlur(img, (0, 0), 0.5 * float(np.sqrt(a[0, 0] ** -2 - 1.0)))
    w, h = camera["resolution"]
    return cv2.warpAffine(img, a.astype(np.float64), (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
