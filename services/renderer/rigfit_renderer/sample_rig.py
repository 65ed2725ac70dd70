"""Deterministic sample character: a stylised human head on a lean deform-only face rig.

Contract of the file written by `build_sample_rig(out_path)`:

* Geometry is a pure function of this module's constants (no randomness, no clock): building twice gives
  the same vertices, vertex-group weights and bones.
* The character faces -Y, +Z is up, the head is about 0.25 m tall with its centre near z = 1.6 m;
  the character's left (``.L``) is +X.
* Meshes: ``Skin`` (skull, brow ridge, nose, cheeks, lips, chin, ears, neck stump: one connected mesh
  with a slit between the lips whose edges roll inward), ``Brow.L/R`` (dark strips on the skin),
  ``MouthCavity`` (near-black bag behind the slit plus a lining just inside the skin around the mouth, so
  the open mouth shows dark from any angle), ``Eye.L/R`` (white with a dark iris and pupil facing -Y),
  ``Lid.T.L``, ``Lid.B.L``, ``Lid.T.R``, ``Lid.B.R`` (shells just outside the eyeballs, dark rim).
  Skin, brows and cavity are built apart, then joined into the one ``Skin`` object (fewer objects render
  faster: about 5,800 vertices in 7 objects render at 50+ frames/s on 2 cores). Every mesh is parented to ``Armature`` and has one Armature modifier using it.
* Materials carry flat ``diffuse_color`` values for Workbench ``color_type='MATERIAL'``.
* ``Armature``: deform bones only, no constraints or drivers; ``root > neck > head > facial bones``, with
  ``lip.B`` a child of ``jaw``. Rest pose is the neutral face; pose channels are identity, rotation mode
  'QUATERNION'. Every bone's local X axis is world +X, so a positive rotation about local X pitches a
  forward-pointing bone downward: it opens ``jaw``, lowers the gaze of ``eye.*``, closes ``lid.T.*``
  (fully at about +30 degrees); ``lid.B.*`` closes with a negative rotation (about -25 degrees).
  Eye and lid bones have their heads at the eyeball centre.
* Weights: the skin is weighted by bone heat (ARMATURE_AUTO) with ``root``, eye and lid bones excluded;
  then weight leaking across the slit is cut (around the mouth the upper side gets no ``jaw``/``lip.B``
  weight, the lower side no ``lip.T``), each facial bone is confined to a radius around itself (the removed weight goes to its
  parent) and the result is normalised. Brows and the cavity lining copy the weights of the nearest /
  underlying skin vertex; eyeballs and lids are rigid (100 % to their bone); the cavity bag is split
  explicitly between ``head`` (upper part) and ``jaw`` (lower part).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from .sample_rig_geometry import (  # noqa: F401 - bone_table, CENTRE and the builders are this module's API too
    CENTRE, EYE_C, EYE_R, MATERIALS, MOUTH_HALF, MOUTH_Z, RINGS, SEGMENTS, bone_table, brow_geometry, shell_geometry,
    skin_geometry, sphere_geometry,
)


# --------------------------------------------------------------------------- bpy assembly
def _mesh_object(bpy, name, verts, faces, face_mats, materials, smooth=True):
    import bmesh

    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, v)) for v in verts], [], [tuple(f) for f in faces])
    names = sorted(set(face_mats), key=list(MATERIALS).index)
    for n in names:
        mesh.materials.append(materials[n])
    mesh.polygons.foreach_set("material_index", [names.index(m) for m in face_mats])
    bm = bmesh.new()
    bm.from_mesh(mesh)
    bmesh.ops.recalc_face_normals(bm, faces=bm.faces)
    bm.to_mesh(mesh)
    bm.free()
    if smooth:
        mesh.shade_smooth()
    mesh.validate()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _build_armature(bpy):
    arm_data = bpy.data.armatures.new("Armature")
    arm = bpy.data.objects.new("Armature", arm_data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for name, parent, head, tail, _heat, _fall in bone_table():
        eb = arm_data.edit_bones.new(name)
        eb.head, eb.tail = tuple(head), tuple(tail)
        direction = (tail - head) / np.linalg.norm(tail - head)
        eb.align_roll(tuple(np.cross((1.0, 0.0, 0.0), direction)))  # local X = world +X
        eb.use_deform = True
        if parent:
            eb.parent = arm_data.edit_bones[parent]
    bpy.ops.object.mode_set(mode="OBJECT")
    for pb in arm.pose.bones:
        pb.rotation_mode = "QUATERNION"
    return arm


def _attach(arm, obj, groups=None):
    """Parent obj to arm with an Armature modifier; groups: {bone: [weights per vertex]}."""
    obj.parent = arm
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    for bone, weights in (groups or {}).items():
        vg = obj.vertex_groups.new(name=bone)
        for i, w in enumerate(weights):
            if w > 0.0:
                vg.add([i], float(w), "REPLACE")


def _segment_distance(p, a, b):
    ba = b - a
    h = np.clip(((p - a) @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(p - a - h[:, None] * ba, axis=1)


def _localise_skin_weights(skin, lower):
    """Read heat weights, confine facial bones to their falloff radius (excess to the parent), cut the
    weights that leak across the mouth slit, normalise, write back; return (rest coords, {bone: weights})."""
    table = bone_table()
    names = [b[0] for b in table]
    n = len(skin.data.vertices)
    W = np.zeros((n, len(names)))
    gi = {vg.index: names.index(vg.name) for vg in skin.vertex_groups if vg.name in names}
    for v in skin.data.vertices:
        for g in v.groups:
            if g.group in gi:
                W[v.index, gi[g.group]] = g.weight
    if (W.sum(1) <= 0).any():
        raise RuntimeError(f"bone heat left {(W.sum(1) <= 0).sum()} skin vertices unweighted")
    co = np.array([v.co for v in skin.data.vertices])
    # the upper side of the slit must not follow the jaw chain, the lower side not lip.T
    jaw_chain = [names.index("jaw"), names.index("lip.B")]
    near_mouth = np.linalg.norm((co - CENTRE - (0, -0.08, MOUTH_Z)) / (1, 1, 1.5), axis=1) < 0.05
    W[np.ix_(~lower & near_mouth, jaw_chain)] = 0.0
    W[lower & near_mouth, names.index("lip.T")] = 0.0
    for k in reversed(range(len(table))):  # children before parents
        name, parent, head, tail, _heat, fall = table[k]
        if fall is None or parent is None:
            continue
        r0, r1 = fall
        t = np.clip((_segment_distance(co, head, tail) - r0) / (r1 - r0), 0.0, 1.0)
        keep = W[:, k] * (1.0 - t * t * (3.0 - 2.0 * t))
        W[:, names.index(parent)] += W[:, k] - keep
        W[:, k] = keep
    W /= W.sum(1, keepdims=True)
    W[W < 1e-4] = 0.0
    W /= W.sum(1, keepdims=True)
    skin.vertex_groups.clear()
    for k, name in enumerate(names):
        if not W[:, k].any():
            continue
        vg = skin.vertex_groups.new(name=name)
        for i in np.nonzero(W[:, k])[0]:
            vg.add([int(i)], float(W[i, k]), "REPLACE")
    return co, {name: W[:, k] for k, name in enumerate(names)}


def build_sample_rig(out_path: str | pathlib.Path) -> None:
    """Build the sample character in a fresh empty scene and save it as a .blend at out_path."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.view_settings.view_transform = "Standard"  # flat colours read as set
    materials = {}
    for name, rgba in MATERIALS.items():
        mat = bpy.data.materials.new(name)
        mat.diffuse_color = rgba
        materials[name] = mat

    verts, faces, mats, lower = skin_geometry()
    n_grid = SEGMENTS * (RINGS - 1) + 2 * MOUTH_HALF + 1  # skin vertices before the inner lip rows
    skin = _mesh_object(bpy, "Skin", verts, faces, mats, materials)
    arm = _build_armature(bpy)

    heat = {b[0]: b[4] for b in bone_table()}
    for bone in arm.data.bones:
        bone.use_deform = heat[bone.name]
    bpy.ops.object.select_all(action="DESELECT")
    skin.select_set(True)
    arm.select_set(True)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.parent_set(type="ARMATURE_AUTO")
    for bone in arm.data.bones:
        bone.use_deform = True
    skin_co, skin_w = _localise_skin_weights(skin, lower)

    for side, sx in (("L", 1.0), ("R", -1.0)):
        c = CENTRE + EYE_C * (sx, 1, 1)
        polar = [6.5, 13.0, 19.5, 26.0, 32.0, *np.linspace(32.0, 180.0, 10)[1:-1]]
        ev, ef = sphere_geometry(c, EYE_R, polar, 24)
        ang = np.degrees(np.arccos(np.clip(-(ev - c)[:, 1] / EYE_R, -1, 1)))
        emats = []
        for f in ef:
            a = ang[list(f)].max()
            emats.append("pupil" if a <= 13.01 else "iris" if a <= 32.01 else "eye_white")
        bv, bf = brow_geometry(sx)  # brows copy the weights of the nearest skin vertex
        near = np.argmin(((bv[:, None, :] - skin_co[None, :, :]) ** 2).sum(-1), axis=1)
        brow = _mesh_object(bpy, f"Brow.{side}", bv, bf, ["brows"] * len(bf), materials)
        _attach(arm, brow, {b: w[near] for b, w in skin_w.items() if w[near].any()})
        eye = _mesh_object(bpy, f"Eye.{side}", ev, ef, emats, materials)
        _attach(arm, eye, {f"eye.{side}": np.ones(len(ev))})
        for lid, (p0, p1, r) in (("T", (20.0, 105.0, EYE_R * 1.10)), ("B", (-105.0, -28.0, EYE_R * 1.07))):
            lv, lf = shell_geometry(c, r, p0, p1, 86.0)
            edge = range(16) if lid == "T" else range(len(lf) - 16, len(lf))  # dark lash line at the rim
            lmats = ["brows" if f in edge else "skin" for f in range(len(lf))]
            obj = _mesh_object(bpy, f"Lid.{lid}.{side}", lv, lf, lmats, materials)
            _attach(arm, obj, {f"lid.{lid}.{side}": np.ones(len(lv))})

    # mouth cavity = a bag behind the slit (head/jaw split by height) + a lining 3.5 mm inside the skin
    # around the mouth (weights of the skin vertex it copies), so every view through the lips ends dark
    mc = CENTRE + (0.0, -0.056, MOUTH_Z - 0.006)
    bv, bf = sphere_geometry(mc, 1.0, np.linspace(0.0, 180.0, 13)[1:-1], 24)
    bv = (bv - mc) * (0.030, 0.028, 0.024) + mc
    t = np.clip((CENTRE[2] + MOUTH_Z + 0.002 - bv[:, 2]) / 0.010, 0.0, 1.0)
    w_bag = {b: np.zeros(len(bv)) for b in skin_w}
    w_bag["jaw"] = t * t * (3.0 - 2.0 * t)
    w_bag["head"] = 1.0 - w_bag["jaw"]
    rel = (skin_co - CENTRE - (0.0, -0.085, MOUTH_Z)) / (1.0, 2.0, 1.2)
    sel = np.nonzero((np.linalg.norm(rel, axis=1) < 0.065) & (np.arange(len(skin_co)) < n_grid))[0]
    remap = {int(i): len(bv) + k for k, i in enumerate(sel)}
    normals = np.array([skin.data.vertices[int(i)].normal for i in sel])
    lv = skin_co[sel] - 0.0035 * normals
    lf = [tuple(remap[v] for v in p.vertices) for p in skin.data.polygons if all(v in remap for v in p.vertices)]
    cv, cf = np.concatenate([bv, lv]), bf + lf
    cw = {b: np.concatenate([w_bag[b], w[sel]]) for b, w in skin_w.items()}
    bag = _mesh_object(bpy, "MouthCavity", cv, cf, ["mouth"] * len(cf), materials)
    _attach(arm, bag, {b: w for b, w in cw.items() if w.any()})

    # one skin object for skin, brows and cavity: fewer draw calls per render (~1-2 ms of ~18)
    for obj in bpy.data.objects:
        obj.select_set(obj.name in ("Skin", "Brow.L", "Brow.R", "MouthCavity"))
    bpy.context.view_layer.objects.active = skin
    bpy.ops.object.join()
    for obj in bpy.data.objects:
        obj.select_set(False)
    bpy.context.view_layer.objects.active = arm
    out = pathlib.Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out.resolve()), compress=False)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build rigfit's deterministic sample face rig (.blend).")
    parser.add_argument("--out", required=True, help="output .blend path")
    args = parser.parse_args(argv)
    build_sample_rig(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
