"""Target generators for the fitting bench (bench/fit.py): ground-truth poses and the frames made from them.

Bench only: fitting code NEVER imports this module (docs/contract.md, "Quality metric"). No bpy here: whatever
needs Blender runs in a subprocess (`rigfit register`, `python -m rigfit_renderer.metric`).

Ground truth (`ground_truths`), each a `GT(name, set, pose, u)`:
  * set "random": u ~ U[0, 1] on every free channel (seeded by [seed, i]), i.e. uniform in the search space;
  * set "hand": expressions made from what the rig has, found by control-name patterns (RECIPES) and oriented
    by PROBING: every free channel of every control is pushed to each end of its range and the mean image-plane
    motion of the face vertices it moves is measured (`probe`); a recipe term picks the channel whose motion
    best matches the wanted direction (e.g. jaw: rotation that moves the chin down) and goes a fraction of the
    way there. "out" is away from the face centre; "left" is the character's left (image right);
  * set "region": one region (jaw, lips, lids, brows, cheeks, eyes) at three sizes (subtle 1.5 px of mean motion
    at what its controls move, medium 4 px, large 8 px), oriented by probing like "hand";
  * set "neutral": the neutral pose itself (its damaged targets measure drift: `abs2d_px`, since ratios are
    undefined for a neutral GT);
  * set "shapekeys" (VRM rigs only): VRM blend-shape presets (a, blink, joy, blink_l) mapped to the imported
    `target_N` keys through the file's VRM extension. The methods fit the registered shape keys beside the
    bones (ControlSpace key rows), so this set measures how well they recover them.
Random and hand GTs are made in a BONES-ONLY space (bench/fit.py passes ControlSpace(reg, shape_keys=False)),
so they stay comparable with runs made before shape keys were fitted.
Target kinds (`make_target`): "clean" (the render of the GT pose through the pool), "degraded" (`damage`: colour
and brightness shift, blur, a shift of a few pixels, noise, JPEG; seeded) and "warped" (`warp`: the neutral
render pushed by the GT motion field, i.e. the posed mesh rasterised with its neutral projections as texture
coordinates, then the same damage).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rigfit_proto.pose import Pose
from rigfit_renderer.metric import FaceSet, load_face_set, project

REPO = Path(__file__).resolve().parents[1]
RIGS = {"sample": REPO / "var/sample/sample_rig.blend",
        "kaiju": REPO / "rigs/kaiju/kaiju-base.glb",
        "godette": REPO / "rigs/godette/Godette_vrm_v4.vrm"}
BIN = Path(sys.executable).parent
MOVE_TOL = 1e-4  # face heights: a probed channel moves a vertex
CACHE_VERSION = b"faces/3"  # part of every vertex-cache key: bump when the npz contents change

# name, terms: (control regex, direction (image right, image up) or "out" for x, fraction, channels, side).
# A term sets one channel per matching control and never re-sets a channel an earlier term of the recipe set.
RECIPES = [
    ("jaw_open", [(r"jaw|^chin$|mandible", (0, -1), 0.8, "rot", None)]),
    ("smile", [(r"corner", (0, 1), 0.8, "any", None), (r"corner", ("out", 0), 0.6, "any", None)]),
    ("brows_up", [(r"brow", (0, 1), 0.8, "any", None)]),
    ("blink", [(r"lid.?t\b|lid.?t[._]|upper.?lid|lid.?up", (0, -1), 1.0, "rot", None),
               (r"lid.?b\b|lid.?b[._]|lower.?lid|lid.?lo", (0, 1), 0.5, "rot", None)]),
    ("asym", [(r"brow", (0, 1), 0.8, "any", "left"), (r"corner", (0, 1), 0.8, "any", "left"),
              (r"corner", ("out", 0), 0.6, "any", "left")]),
    ("nose_up", [(r"nose", (0, 1), 0.8, "any", None)]),
    ("mix", [(r"jaw|^chin$|mandible", (0, -1), 0.4, "rot", None), (r"corner", (0, 1), 0.6, "any", None),
             (r"corner", ("out", 0), 0.4, "any", None), (r"brow", (0, 1), 0.5, "any", None),
             (r"nose", (0, 1), 0.5, "any", None)]),
]
VRM_PRESETS = ("a", "blink", "joy", "blink_l")
# set "region": one face region at a time at three sizes (mean image motion of the vertices each control moves,
# px at the registration's resolution); a size a control cannot reach is taken as far as its range goes.
REGIONS = [
    ("jaw", [(r"jaw|^chin$|chin(?!.*(tip|end))|mandible", (0, -1), "rot")]),
    ("lips", [(r"corner|lip", ("out", 1), "any")]),
    ("lids", [(r"lid|blink", (0, -1), "any")]),
    ("brows", [(r"brow", (0, 1), "any")]),
    ("cheeks", [(r"cheek|zygo|masseter", (0, 1), "any")]),
    ("eyes", [(r"eye(?!.*(lid|brow|lash|blink))", (1, 0), "rot")]),
]
SIZES_PX = {"subtle": 1.5, "medium": 4.0, "large": 8.0}


@dataclass
class GT:
    name: str  # expression name ("random3", "jaw_open", "vrm_blink")
    set: str  # "random" | "hand" | "shapekeys"
    pose: Pose  # absolute pose (what the target is rendered from)
    u: np.ndarray | None  # (C, 6) unit parameters in the bones-only space, None for shape-key poses


# -- subprocess helpers ----------------------------------------------------------------------------------
def _run(cmd: list, timeout: float) -> str:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd[:3]))} failed: {(proc.stderr or proc.stdout)[-1500:]}")
    return proc.stdout


REGISTER_ARGS: list[str] = []  # extra `rigfit register` arguments for every rig (bench/zoo.py --renderer)


def register(name: str, root: Path) -> Path:
    """Registration folder of a known rig under root/reg/<name> (registered once; again if the rig is newer)."""
    rig = RIGS[name]
    if name == "sample" and not rig.is_file():
        _run([BIN / "python", "-m", "rigfit_renderer.sample_rig", "--out", rig], timeout=300)
    out = root / "reg" / name
    reg = out / "registration.json"
    if not reg.is_file() or reg.stat().st_mtime < rig.stat().st_mtime:
        _run([BIN / "rigfit", "register", rig, "--out", out, *REGISTER_ARGS], timeout=600)
    return out


def pose_json(pose: Pose) -> dict:
    return pose.model_dump(mode="json", exclude_none=True)


def face_set(reg_dir: Path, poses: list[Pose], cache: Path, all_vertices: bool = False) -> FaceSet:
    """Face vertices of `poses` through the metric CLI, cached by content (registration + poses)."""
    doc = json.dumps([pose_json(p) for p in poses], sort_keys=True)
    h = hashlib.sha256(CACHE_VERSION + (reg_dir / "registration.json").read_bytes() + doc.encode()
                       + bytes([all_vertices]))
    out = cache / f"faces-{h.hexdigest()[:20]}.npz"
    if not out.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        src = out.with_name(f"{out.stem}.{os.getpid()}.json")  # concurrent runs each write their own
        src.write_text(doc)
        tmp = out.with_name(f"{out.stem}.{os.getpid()}.part.npz")
        _run([BIN / "python", "-m", "rigfit_renderer.metric", reg_dir, src, tmp, *(["--all"] if all_vertices else [])],
             timeout=600)
        tmp.replace(out)
        src.unlink()
    return load_face_set(out)


# -- ground truth ----------------------------------------------------------------------------------------
def random_gts(space, n: int, seed: int) -> list[GT]:
    out = []
    for i in range(n):
        u = np.where(space.free, np.random.default_rng([seed, i]).uniform(0, 1, space.shape), space.neutral())
        out.append(GT(f"random{i}", "random", space.to_pose(u), u))
    return out


def probe(reg_dir: Path, space, cache: Path) -> dict:
    """{control: {"side": image-x offset of what it moves (pixels, + = image right), "moves": {(axis, end):
    (2,) mean image motion (right, up) in pixels of the vertices it moves}}}."""
    keys, poses = [], [Pose()]
    for c, name in enumerate(space.names):
        for a in np.flatnonzero(space.free[c]):
            for end in (0.0, 1.0):
                u = space.neutral()
                u[c, a] = end
                keys.append((name, int(a), end))
                poses.append(space.to_pose(u))
    fs = face_set(reg_dir, poses, cache)
    px = project(fs.vertices, fs.camera)  # (P, N, 2)
    centre = px[0, :, 0].mean()
    out: dict = {n: {"side": 0.0, "moves": {}} for n in space.names}
    for k, (name, a, end) in enumerate(keys):
        d3 = np.linalg.norm(fs.vertices[k + 1] - fs.vertices[0], axis=1)
        moved = d3 > MOVE_TOL * fs.face_height
        if not moved.any():
            continue
        d = px[k + 1, moved] - px[0, moved]
        out[name]["moves"][(a, end)] = np.array([d[:, 0].mean(), -d[:, 1].mean()])
        out[name]["side"] = float(px[0, moved, 0].mean() - centre)
    return out


def _term(space, u: np.ndarray, probes: dict, regex: str, direction, frac, channels: str, side,
          min_px: float = 0.0) -> bool:
    """Apply one recipe term to u in place; True if some control matched and moved the wanted way. `frac`: the
    share of the way to the channel's range end, or a function of the motion (px) that the end gives; a channel
    whose range end moves the image by less than `min_px` is not a candidate (its motion is mostly depth)."""
    hit = False
    for c, name in enumerate(space.names):
        info = probes[name]
        if not re.search(regex, name.lower()) or (side == "left" and info["side"] <= 0):
            continue
        dx = (1.0 if info["side"] >= 0 else -1.0) if direction[0] == "out" else float(direction[0])
        want = np.array([dx, float(direction[1])])
        want /= np.linalg.norm(want)
        best, best_s = None, 0.0
        for (a, end), d in info["moves"].items():
            if (channels == "rot" and a < 3) or (channels == "loc" and a >= 3) or u[c, a] != space.u_neutral[c, a] \
                    or float(np.linalg.norm(d)) < min_px:
                continue
            along = float(d @ want)
            s = along - 0.5 * float(np.linalg.norm(d - along * want))
            if s > best_s:
                best, best_s = (a, end), s
        if best is not None:
            a, end = best
            f = frac(float(np.linalg.norm(info["moves"][best]))) if callable(frac) else frac
            u[c, a] = space.u_neutral[c, a] + f * (end - space.u_neutral[c, a])
            hit = True
    return hit


def hand_gts(space, probes: dict) -> list[GT]:
    """The RECIPES this rig can make (a recipe needs at least one term that matched)."""
    out = []
    for name, terms in RECIPES:
        u = space.neutral()
        if any([_term(space, u, probes, *t) for t in terms]):
            out.append(GT(name, "hand", space.to_pose(u), u))
    return out


def region_gts(space, probes: dict) -> list[GT]:
    """Set "region": REGIONS x SIZES_PX the rig can make (`jaw-subtle`, ...): every control of the region moves
    its best channel for the region's direction so that what it moves travels about the size in pixels (channels
    that cannot move the image that far are passed over: a GT of depth motion measures nothing)."""
    out = []
    for region, terms in REGIONS:
        for size, px in SIZES_PX.items():
            u = space.neutral()
            reach = lambda motion, px=px: min(1.0, px / max(motion, 1e-6))  # noqa: E731 - linear in the channel
            if any([_term(space, u, probes, rx, d, reach, ch, None, px) for rx, d, ch in terms]):
                out.append(GT(f"{region}-{size}", "region", space.to_pose(u), u))
    return out


def _vrm_json(path: Path) -> dict | None:
    data = path.read_bytes()
    if data[:4] != b"glTF":
        return None
    n = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20:20 + n])


def vrm_gts(rig: Path, reg) -> list[GT]:
    """VRM 0.x blend-shape presets as shape-key poses (`target_N` keys of the mesh with as many targets)."""
    doc = _vrm_json(rig) if rig.suffix.lower() in (".vrm", ".glb") else None
    master = (doc or {}).get("extensions", {}).get("VRM", {}).get("blendShapeMaster") or {}
    groups = master.get("blendShapeGroups")
    if not groups:
        return []
    by_mesh: dict[str, dict[str, tuple]] = {}
    for sk in reg.shape_keys:
        by_mesh.setdefault(sk.mesh, {})[sk.name] = tuple(sk.range)
    out = []
    for g in groups:
        if (g.get("presetName") or "").lower() not in VRM_PRESETS or not g.get("binds"):
            continue
        keys = {}
        for b in g["binds"]:
            n_targets = len(doc["meshes"][b["mesh"]]["primitives"][0].get("targets", []))
            mesh = next((m for m, ks in by_mesh.items() if len(ks) == n_targets), None)
            rng = by_mesh.get(mesh, {}).get(f"target_{b['index']}")
            if rng is not None:
                keys[f"{mesh}/target_{b['index']}"] = float(np.clip(b["weight"] / 100.0, *rng))
        if keys:
            out.append(GT(f"vrm_{g['presetName'].lower()}", "shapekeys", Pose(shape_keys=keys), None))
    return out


def ground_truths(name: str, reg_dir: Path, reg, space, n_random: int, seed: int, cache: Path,
                  expressions: list[str] | None = None) -> list[GT]:
    """Random, hand-made and (VRM) shape-key GTs of one rig; `expressions` keeps only those names (+ randoms)."""
    probes = probe(reg_dir, space, cache)
    gts = hand_gts(space, probes) + region_gts(space, probes) + vrm_gts(RIGS[name], reg)
    if expressions is not None:
        gts = [g for g in gts if g.name in expressions]
    return random_gts(space, n_random, seed) + gts + [GT("neutral", "neutral", Pose(), space.neutral())]


def transferred_gts(gts: list[GT], space, to_space) -> list[GT]:
    """Another rig's GTs in `to_space` (the same character: a variant of the rig `space` belongs to): each GT's u
    copied row by row where the row's name is in both spaces (rows only one has stay neutral), its pose made in
    `to_space`; GTs without a u (shape-key poses) are kept as they are. A variant is then fitted to the same
    expressions as its base, not to GTs of its own probing, whose choices flip on float noise."""
    out = []
    for g in gts:
        if g.u is None:
            out.append(g)
            continue
        u = to_space.neutral()
        for i, name in enumerate(space.names):
            if name in to_space.names:
                u[to_space.names.index(name)] = g.u[i]
        out.append(GT(g.name, g.set, to_space.to_pose(u), u))
    return out


# -- images ----------------------------------------------------------------------------------------------
def damage(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> the same with deepfake-like damage (every amount drawn from rng):
    per-channel gain 0.9-1.1 and offset +-10, brightness +-15, Gaussian blur sigma 0.4-1.2, a shift of up to
    3 px each way (edges replicated), Gaussian noise sigma 2-5, JPEG quality 55-85."""
    h, w = img.shape[:2]
    f = img.astype(np.float32) * rng.uniform(0.9, 1.1, 3) + rng.uniform(-10, 10, 3) + rng.uniform(-15, 15)
    f = cv2.GaussianBlur(f, (0, 0), float(rng.uniform(0.4, 1.2)))
    dx, dy = (int(v) for v in rng.integers(-3, 4, 2))
    f = cv2.warpAffine(f, np.float32([[1, 0, dx], [0, 1, dy]]), (w, h), borderMode=cv2.BORDER_REPLICATE)
    f += rng.normal(0.0, float(rng.uniform(2, 5)), f.shape).astype(np.float32)
    u8 = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    quality = int(rng.integers(55, 86))
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def source_map(neutral: np.ndarray, posed: np.ndarray, triangles: np.ndarray,
               camera: dict) -> tuple[np.ndarray, np.ndarray]:
    """The GT motion field as a backward map: ((H, W, 2) float32 cv2.remap coordinates, (H, W) bool covered).

    neutral, posed: (V, 3) world positions of every skinned-mesh vertex; triangles: (T, 3) rows of them. The
    posed triangles are rasterised (painter's order: far first, by mean camera depth) into a triangle-id
    buffer; each covered pixel centre gets its barycentric coordinates in its triangle, and the map points to
    the same surface point projected at neutral (a centre just outside its triangle by the triangle's own
    affine map: no motion maps every pixel to itself). Uncovered pixels map to themselves.
    """
    w, h = camera["resolution"]
    p0, p1 = project(neutral, camera), project(posed, camera)  # (V, 2) pixels, (0, 0) = top-left corner
    ids = _triangle_ids(p1, posed, triangles, camera)
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    src = np.stack([gx, gy], axis=-1)
    covered = ids >= 0
    ys, xs = np.nonzero(covered)
    tri = triangles[ids[ys, xs]]  # (K, 3)
    q = np.stack([xs + 0.5, ys + 0.5], axis=1)
    a, b, c = p1[tri[:, 0]], p1[tri[:, 1]], p1[tri[:, 2]]
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-12
    safe = np.where(ok, den, 1.0)
    bv = np.where(ok, (d11 * d20 - d01 * d21) / safe, 1 / 3)
    bw = np.where(ok, (d00 * d21 - d01 * d20) / safe, 1 / 3)
    bary = np.stack([1 - bv - bw, bv, bw], axis=1)  # a centre just outside: the triangle's map extended,
    clamped = np.clip(bary, 0, None)  # unless a sliver's map would throw it far (then onto the triangle)
    clamped /= np.maximum(clamped.sum(1, keepdims=True), 1e-12)
    ext, near = ((b[:, :, None] * p0[tri]).sum(axis=1) for b in (bary, clamped))
    far = np.linalg.norm(ext - near, axis=1) > 1.0
    src[ys, xs] = np.where(far[:, None], near, ext) - 0.5
    return src, covered


def _triangle_ids(px: np.ndarray, world: np.ndarray, triangles: np.ndarray, camera: dict) -> np.ndarray:
    """(H, W) int32: the triangle (row of `triangles`) that covers each pixel of the vertices' projection `px`
    (V, 2), nearest last (painter's order by mean camera depth of `world` (V, 3)); -1 where none does."""
    w, h = camera["resolution"]
    m = np.asarray(camera["matrix_world"], np.float64)
    depth = ((world - m[:3, 3]) @ m[:3, :3])[:, 2]  # larger = nearer the camera
    ids = np.full((h, w), -1, np.int32)
    pts = np.rint(np.clip(px - 0.5, -1e4, 1e4) * 16).astype(np.int32)[triangles]  # (T, 3, 2), 4 fraction bits
    for t in np.argsort(depth[triangles].mean(axis=1)):
        cv2.fillConvexPoly(ids, pts[t], int(t), lineType=cv2.LINE_8, shift=4)
    return ids


def warp(neutral_img: np.ndarray, neutral: np.ndarray, posed: np.ndarray, triangles: np.ndarray,
         camera: dict) -> np.ndarray:
    """The neutral render (H, W, 3) pushed by the motion of the vertices from `neutral` to `posed` (V, 3):
    what the posed mesh covers comes from the neutral render's same surface point; what the mesh covered at
    neutral and no longer covers shows the background (the median border colour of the neutral render); the
    rest (the background, geometry no skinned mesh holds) stays as it was. No motion gives the neutral render."""
    src, covered = source_map(neutral, posed, triangles, camera)
    out = cv2.remap(neutral_img, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    border = np.concatenate([neutral_img[0], neutral_img[-1], neutral_img[:, 0], neutral_img[:, -1]])
    uncovered = (_triangle_ids(project(neutral, camera), neutral, triangles, camera) >= 0) & ~covered
    out[uncovered] = np.median(border, axis=0).astype(np.uint8)  # elsewhere src is the identity
    return out


def make_target(kind: str, clean: np.ndarray, neutral_img: np.ndarray, all_neutral: np.ndarray,
                all_gt: np.ndarray, triangles: np.ndarray, camera: dict, rng: np.random.Generator) -> np.ndarray:
    """The target frame of one GT. clean: its render; all_*: (V, 3) every skinned-mesh vertex; triangles (T, 3)."""
    if kind == "clean":
        return clean
    if kind == "degraded":
        return damage(clean, rng)
    if kind == "warped":
        return damage(warp(neutral_img, all_neutral, all_gt, triangles, camera), rng)
    raise ValueError(f"unknown target kind {kind!r}: clean, degraded or warped")
