"""The quality metric of docs/contract.md ("Quality metric"): face vertices of poses, and the ratios on them.

Used by the bench and the tests only; the fitter never sees ground truth and never imports this module.

Two halves:

* bpy side, `face_vertices(folder, poses)`: loads the registration's `scene.blend` through BlenderEngine,
  applies each pose (`BlenderEngine.apply`) and reads the evaluated world positions of the FACE vertices of
  all skinned meshes (`rigdata.evaluated_positions`, concatenated in `skinned_meshes` order). bpy is imported
  inside the function, so `import rigfit_renderer.metric` stays cheap and the pure half works without bpy.

  The face-vertex rule (fixed per registration, independent of the poses):
    1. a vertex whose summed normalised deform weight of the facial controls AND all their descendant bones is
       > 0 (so an unweighted jaw that moves weighted children still counts);
    2. plus every vertex that a registered shape key moves (|key.co - relative_key.co| > 1e-6 face heights, the
       offset taken to world units through the mesh object's transform: a mesh in cm is not 100x as mobile);
    3. plus, for a control whose whole subtree carries no weight (a control-rig control acting through
       constraints), every vertex that moving one of its free channels to the top of its range moves by more
       than 1e-4 face heights (one evaluation per free channel).

* pure side (numpy only): `ratio3d`, `ratio2d`, `abs_error_pct`, `nearly_neutral`, `frame_metrics`, and
  `load_face_set` / `ratios_from_npz` for the npz files the CLI writes.

    ratio3d = sum_i |fit_i - gt_i| / sum_i |neutral_i - gt_i|     (Euclidean norms over face vertices i)
    ratio2d = the same on pixel positions through the registered camera
    abs3d_pct = mean_i |fit_i - gt_i| / face_height * 100

  A GT is NEARLY NEUTRAL when mean_i |neutral_i - gt_i| < 1e-3 * face_height; such a frame counts by absolute
  error only (its ratios are None in `frame_metrics`).

CLI (subprocess use, so processes without bpy can compute ratios):

    python -m rigfit_renderer.metric REG_DIR POSES.json OUT.npz [--all]

POSES.json is a list of pose objects `{"bones": ..., "shape_keys": ...}`, or `{"poses": [...]}`, or an
animation document (`{"frames": [...]}`; each frame's bones/shape_keys are used). OUT.npz holds
`vertices` (P, N, 3) float64, `index` (N,) int64 (face vertex -> row of all skinned-mesh vertices),
`face_height` (), `camera` (JSON string of registration.camera) and, with --all, `all_vertices` (P, V, 3) and
`triangles` (T, 3) int64 (the meshes' loop triangles as rows of all_vertices: for rasterising).
Exit 1 with one line on stderr on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NEAR_NEUTRAL = 1e-3  # face heights per vertex, on average
KEY_TOL = 1e-6  # face heights: a shape key "moves" a vertex
PROBE_TOL = 1e-4  # face heights: a probed channel "moves" a vertex


@dataclass
class FaceSet:
    """Face vertices of P poses and what is needed to project and normalise them."""

    vertices: np.ndarray  # (P, N, 3) float64 world positions of the face vertices
    index: np.ndarray  # (N,) int64 rows of the face vertices among all skinned-mesh vertices
    face_height: float  # metres (registration face_height)
    camera: dict  # registration.camera as a plain dict (type, matrix_world, ortho_scale, ..., resolution)
    all_vertices: np.ndarray | None = None  # (P, V, 3) every skinned-mesh vertex, when asked for
    triangles: np.ndarray | None = None  # (T, 3) int64 rows of all_vertices, with all_vertices


# -- pure half ------------------------------------------------------------------------------------------
def project(points: np.ndarray, camera: dict) -> np.ndarray:
    """(..., 3) world points -> (..., 2) pixels (x right, y down, (0, 0) top-left) through the camera."""
    pts = np.asarray(points, np.float64)
    flat = pts.reshape(-1, 3)
    w, h = camera["resolution"]
    if camera["type"] == "ORTHO":
        from .geometry import project_ortho

        px = project_ortho(flat, camera["matrix_world"], camera["ortho_scale"], (w, h))
    else:  # PERSP, sensor_fit AUTO: the larger image side spans the sensor width
        m = np.asarray(camera["matrix_world"], np.float64)
        local = (flat - m[:3, 3]) @ m[:3, :3]
        depth = np.maximum(-local[:, 2], 1e-12)
        f = camera["lens_mm"] / camera["sensor_width_mm"] * max(w, h)
        px = np.stack([w / 2 + f * local[:, 0] / depth, h / 2 - f * local[:, 1] / depth], axis=1)
    return px.reshape(*pts.shape[:-1], 2)


def _sum_norm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).sum())


def ratio3d(fit: np.ndarray, gt: np.ndarray, neutral: np.ndarray) -> float:
    """sum|fit - gt| / sum|neutral - gt| over (N, 3) vertices; nan when GT equals neutral exactly."""
    den = _sum_norm(neutral, gt)
    return _sum_norm(fit, gt) / den if den > 0 else float("nan")


def ratio2d(fit: np.ndarray, gt: np.ndarray, neutral: np.ndarray, camera: dict) -> float:
    """ratio3d of the (N, 2) pixel positions of (N, 3) world vertices through the registered camera."""
    return ratio3d(project(fit, camera), project(gt, camera), project(neutral, camera))


def abs_error_pct(fit: np.ndarray, gt: np.ndarray, face_height: float) -> float:
    """Mean Euclidean vertex error of (N, 3) arrays in % of the face height."""
    n = max(len(gt), 1)
    return 100.0 * _sum_norm(fit, gt) / n / face_height


def nearly_neutral(gt: np.ndarray, neutral: np.ndarray, face_height: float, tol: float = NEAR_NEUTRAL) -> bool:
    """True when mean|neutral - gt| per vertex is below tol face heights (the ratio is then meaningless)."""
    return _sum_norm(neutral, gt) / max(len(gt), 1) < tol * face_height


def frame_metrics(fit: np.ndarray, gt: np.ndarray, neutral: np.ndarray, face_height: float,
                  camera: dict) -> dict:
    """All numbers of one frame from (N, 3) face vertices of the fit, the GT and the neutral pose.

    Returns {"ratio3d", "ratio2d" (None when nearly neutral), "abs3d_pct", "abs2d_px" (mean pixel error),
    "gt_motion_pct" (mean |neutral - gt| in % of face height), "nearly_neutral"}.
    """
    near = nearly_neutral(gt, neutral, face_height)
    n = max(len(gt), 1)
    return {"ratio3d": None if near else ratio3d(fit, gt, neutral),
            "ratio2d": None if near else ratio2d(fit, gt, neutral, camera),
            "abs3d_pct": abs_error_pct(fit, gt, face_height),
            "abs2d_px": _sum_norm(project(fit, camera), project(gt, camera)) / n,
            "gt_motion_pct": abs_error_pct(neutral, gt, face_height),
            "nearly_neutral": bool(near)}


def save_face_set(path: str | Path, fs: FaceSet) -> None:
    arrays = {"vertices": fs.vertices, "index": fs.index, "face_height": np.float64(fs.face_height),
              "camera": np.array(json.dumps(fs.camera))}
    if fs.all_vertices is not None:
        arrays["all_vertices"] = fs.all_vertices
        arrays["triangles"] = fs.triangles if fs.triangles is not None else np.zeros((0, 3), np.int64)
    np.savez(path, **arrays)


def load_face_set(path: str | Path) -> FaceSet:
    """Read an npz written by the CLI (or save_face_set)."""
    with np.load(path, allow_pickle=False) as z:
        return FaceSet(vertices=z["vertices"], index=z["index"], face_height=float(z["face_height"]),
                       camera=json.loads(str(z["camera"])),
                       all_vertices=z["all_vertices"] if "all_vertices" in z.files else None,
                       triangles=z["triangles"] if "triangles" in z.files else None)


def ratios_from_npz(path: str | Path, fit: int, gt: int, neutral: int = 0) -> dict:
    """frame_metrics of poses fit, gt, neutral (indices along the npz's pose axis)."""
    fs = load_face_set(path)
    v = fs.vertices
    return frame_metrics(v[fit], v[gt], v[neutral], fs.face_height, fs.camera)


# -- bpy half -------------------------------------------------------------------------------------------
def _face_mask(reg, arm, meshes: list[str], engine) -> np.ndarray:
    """(V,) bool face vertices of all skinned meshes (the rule in the module docstring)."""
    import bpy

    from rigfit_proto.pose import BoneChannels, Pose

    from .rig_model_export import channels_at
    from .rigdata import bone_tree, evaluated_positions, mesh_weights, subtree_weight

    fh = float(reg.face_height)
    tree = bone_tree(arm)
    weights = mesh_weights(arm, meshes)
    counts = [len(bpy.data.objects[m].data.vertices) for m in meshes]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    bones = set()
    for c in reg.facial_controls:
        bones |= {c.name, *tree.descendants(c.name)}
    mask = subtree_weight(weights, bones) > 0 if weights else np.zeros(offsets[-1], bool)
    for sk in reg.shape_keys:  # rule 2
        obj = bpy.data.objects.get(sk.mesh)
        if obj is None or sk.mesh not in meshes or not obj.data.shape_keys:
            continue
        kb = obj.data.shape_keys.key_blocks.get(sk.name)
        if kb is None:
            continue
        co, ref = (np.empty(len(b.data) * 3) for b in (kb, kb.relative_key))
        kb.data.foreach_get("co", co)
        kb.relative_key.data.foreach_get("co", ref)
        world = np.asarray(obj.matrix_world, np.float64)[:3, :3]  # key offsets are in the mesh's own units
        moved = np.linalg.norm((co - ref).reshape(-1, 3) @ world.T, axis=1) > KEY_TOL * fh
        i = meshes.index(sk.mesh)
        mask[offsets[i]:offsets[i + 1]] |= moved
    unweighted = [c for c in reg.facial_controls
                  if not (subtree_weight(weights, {c.name, *tree.descendants(c.name)}) > 0).any()]
    if unweighted:  # rule 3
        engine.apply(Pose())
        base = evaluated_positions(meshes)
        for c in unweighted:
            ranges = [*c.search_space.location, *c.search_space.rotation_euler_deg]
            for axis, (lo, hi) in enumerate(ranges):
                if hi <= lo:
                    continue
                d = np.zeros(6)
                d[axis] = hi if abs(hi) >= abs(lo) else lo
                loc, q = channels_at(c, d)
                engine.apply(Pose(bones={c.name: BoneChannels(location=tuple(loc), rotation_quaternion=tuple(q))}))
                mask |= np.linalg.norm(evaluated_positions(meshes) - base, axis=1) > PROBE_TOL * fh
        engine.apply(Pose())
    return mask


def face_vertices(folder: str | Path, poses: list, all_vertices: bool = False) -> FaceSet:
    """Face vertices (P, N, 3) of each pose (rigfit_proto Pose objects) on the registration in `folder`."""
    from .engine import BlenderEngine
    from .errors import RenderError
    from .rigdata import evaluated_positions

    engine = BlenderEngine()
    reg = engine.load(folder)
    import bpy

    meshes = list(getattr(reg, "skinned_meshes", None) or [])
    if not meshes:
        raise RenderError("rig_load_failed", f"{folder}/registration.json lists no skinned_meshes: register again")
    if not getattr(reg, "face_height", None):
        raise RenderError("rig_load_failed", f"{folder}/registration.json has no face_height: register again")
    arm = bpy.data.objects[reg.rig.armature]
    mask = _face_mask(reg, arm, meshes, engine)
    index = np.flatnonzero(mask)
    out, full = [], []
    for pose in poses:
        engine.apply(pose)
        pos = evaluated_positions(meshes)  # (V, 3)
        if len(pos) != len(mask):
            raise RenderError("bad_value", "the evaluated meshes change their vertex count (a generative "
                                           "modifier?): face vertices cannot be matched")
        out.append(pos[index])
        if all_vertices:
            full.append(pos)
    n, tris = len(index), None
    if all_vertices:
        tris, offset = [], 0
        for name in meshes:
            me = bpy.data.objects[name].data
            me.calc_loop_triangles()
            t = np.empty(len(me.loop_triangles) * 3, np.int32)
            me.loop_triangles.foreach_get("vertices", t)
            tris.append(t.reshape(-1, 3).astype(np.int64) + offset)
            offset += len(me.vertices)
        tris = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    return FaceSet(vertices=np.array(out, np.float64).reshape(len(poses), n, 3), index=index.astype(np.int64),
                   face_height=float(reg.face_height), camera=reg.camera.model_dump(),
                   all_vertices=np.array(full, np.float64).reshape(len(poses), len(mask), 3) if all_vertices else None,
                   triangles=tris)


def read_poses(path: str | Path) -> list:
    """Pose objects from a POSES.json (list, {"poses": [...]} or an animation document)."""
    from rigfit_proto.pose import Pose

    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    if isinstance(doc, dict):
        doc = doc.get("poses", doc.get("frames"))
    if not isinstance(doc, list):
        raise ValueError("expected a list of poses, {\"poses\": [...]} or an animation document")
    return [Pose.model_validate({k: p[k] for k in ("bones", "shape_keys") if k in p}) for p in doc]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rigfit_renderer.metric", description=__doc__.split("\n")[0])
    ap.add_argument("reg_dir")
    ap.add_argument("poses")
    ap.add_argument("out")
    ap.add_argument("--all", action="store_true", help="also write every skinned-mesh vertex (all_vertices)")
    ap.add_argument("--debug", action="store_true")
    a = ap.parse_args(argv)
    try:
        poses = read_poses(a.poses)
        fs = face_vertices(a.reg_dir, poses, all_vertices=a.all)
        save_face_set(a.out, fs)
    except Exception as e:  # noqa: BLE001 - one line for the user, traceback with --debug
        if a.debug:
            raise
        print(f"metric: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 1
    print(json.dumps({"out": a.out, "poses": len(poses), "face_vertices": int(fs.vertices.shape[1])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
