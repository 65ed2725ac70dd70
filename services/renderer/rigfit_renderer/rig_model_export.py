"""Export the rig model (rigfit_proto.rig_model) from the prepared scene and check it against Blender.

`export_and_check(folder, reg)` runs at registration on the scene the render engine loaded (the one image
path): it builds the RigModel from the armature and skinned meshes at the neutral pose, writes
`folder/rig_model.npz`, then sets N seeded random poses inside the facial controls' search spaces (and
random values of the registered shape keys) in Blender and compares the depsgraph's evaluated world vertices
of every skinned mesh with `rig_model.evaluate` (fed the pose channels Blender holds, as its
`matrix_basis`). The result becomes registration.json `rig_model`:

    exact = no unsupported feature was found AND max_error <= max(EXACT_ABS, EXACT_REL * face_height)
    max_error = max over poses and vertices of |v_blender - v_model| (Euclidean, metres)
    reason = what linear blend skinning + shape keys cannot reproduce here (None when exact)

Unsupported (found by inspection, whether or not the random poses happen to reveal it): Armature modifier
options other than plain vertex-group LBS (preserve volume = dual quaternions, multi modifier, envelopes, a
modifier vertex group), more than one Armature modifier or one on another armature, other enabled
modifiers, constraints or drivers on bones whose pose depends on the facial controls, drivers on shape keys,
B-bones (segments > 1) with weights, non-relative shape keys, a mesh parented to a moving bone.
Constraints on bones the controls do not move are fine: their neutral pose matrix is exported as fixed.
"""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path

import bpy
import mathutils
import numpy as np

from rigfit_proto.registration import Registration, RigModelCheck
from rigfit_proto.rig_model import ZERO_WEIGHT, RigModel, evaluate

from .rigdata import evaluated_positions

log = logging.getLogger("rigfit.renderer.rig_model")
EXACT_ABS = 1e-6  # metres: float32 vertex coordinates carry about 1e-7 m of noise on a metre-sized rig
EXACT_REL = 1e-5  # of the face height
CHECK_POSES = 6
CHECK_SEED = 20240607
_LIMITS = {"LIMIT_LOCATION", "LIMIT_ROTATION", "LIMIT_SCALE", "LIMIT_DISTANCE"}
_BONE_PATH = re.compile(r'pose\.bones\["((?:[^"\\]|\\.)*)"\]')


def _m4(m) -> np.ndarray:
    return np.array([list(r) for r in m], np.float64)


def _bone_order(arm: bpy.types.Object) -> list[str]:
    out: list[str] = []

    def walk(b):
        out.append(b.name)
        for c in b.children:
            walk(c)

    for b in arm.data.bones:
        if b.parent is None:
            walk(b)
    return out


def _active_constraints(pb) -> list:
    return [c for c in pb.constraints if not c.mute and c.influence > 0 and getattr(c, "enabled", True)]


def _constraint_bone_targets(c, arm) -> set[str]:
    out = set()
    if c.type == "ARMATURE":
        out |= {t.subtarget for t in c.targets if t.target == arm and t.subtarget}
    if getattr(c, "target", None) == arm and getattr(c, "subtarget", ""):
        out.add(c.subtarget)
    if getattr(c, "pole_target", None) == arm and getattr(c, "pole_subtarget", ""):
        out.add(c.pole_subtarget)
    return out


def _driver_bone_targets(fc, arm) -> set[str]:
    out = set()
    for var in fc.driver.variables:
        for t in var.targets:
            if t.id == arm:
                if getattr(t, "bone_target", ""):
                    out.add(t.bone_target)
                out |= set(_BONE_PATH.findall(getattr(t, "data_path", "") or ""))
    return out


def _drivers(idb) -> list:
    ad = getattr(idb, "animation_data", None)
    return list(ad.drivers) if ad else []


def _moving_bones(arm, controls: list[str]) -> tuple[set[str], dict[str, list[str]]]:
    """Bones whose pose depends on the controls' channels (through parents, constraint targets, driver
    variables), and per bone why it is not plain forward kinematics (constraints, drivers)."""
    children: dict[str, list[str]] = {}
    for b in arm.data.bones:
        if b.parent:
            children.setdefault(b.parent.name, []).append(b.name)
    special: dict[str, list[str]] = {}
    deps: dict[str, set[str]] = {}
    for pb in arm.pose.bones:
        cons = [c for c in _active_constraints(pb) if c.type not in _LIMITS]
        if cons:
            special.setdefault(pb.name, []).append("constraints " + ", ".join(sorted({c.type for c in cons})))
            for c in cons:
                deps.setdefault(pb.name, set()).update(_constraint_bone_targets(c, arm))
    for fc in _drivers(arm):
        m = _BONE_PATH.match(fc.data_path)
        if m:
            special.setdefault(m.group(1), []).append("drivers")
            deps.setdefault(m.group(1), set()).update(_driver_bone_targets(fc, arm))
    moving: set[str] = set()
    todo = [c for c in controls if c in arm.pose.bones]
    while todo:
        b = todo.pop()
        if b in moving:
            continue
        moving.add(b)
        todo.extend(children.get(b, []))
        todo.extend(o for o, targets in deps.items() if b in targets and o not in moving)
    return moving, special


def _shape_key_mix(obj, listed: set[str], reasons: list[str]):
    """(basis (V,3), neutral mix (V,3), {key name: (delta (V,3), neutral value, (min, max))})."""
    me = obj.data
    n = len(me.vertices)
    key = me.shape_keys
    if key is None:
        co = np.empty(n * 3)
        me.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        return co, co.copy(), {}
    if not key.use_relative:
        reasons.append(f"mesh {obj.name!r}: absolute (non-relative) shape keys")
    if obj.show_only_shape_key:
        reasons.append(f"mesh {obj.name!r}: shape key pinning (show_only_shape_key) is on")
    if _drivers(key):
        driven = sorted({fc.data_path for fc in _drivers(key)})
        reasons.append(f"mesh {obj.name!r}: drivers on shape keys ({', '.join(driven[:3])})")

    def coords(kb):
        a = np.empty(n * 3)
        kb.data.foreach_get("co", a)
        return a.reshape(-1, 3)

    group_w = {}
    for vg in obj.vertex_groups:
        group_w[vg.name] = None
    basis = coords(key.reference_key)
    mix = basis.copy()
    out = {}
    for kb in key.key_blocks:
        if kb == key.reference_key:
            continue
        delta = coords(kb) - coords(kb.relative_key)
        if kb.vertex_group:
            vg = obj.vertex_groups.get(kb.vertex_group)
            w = np.zeros(n)
            if vg is not None:
                for v in me.vertices:
                    for g in v.groups:
                        if g.group == vg.index:
                            w[v.index] = g.weight
            delta *= w[:, None]
        if kb.mute:
            delta[:] = 0.0
        value = float(kb.value)
        mix += value * delta
        if kb.name in listed:
            out[kb.name] = (delta, value, (float(kb.slider_min), float(kb.slider_max)))
    return basis, mix, out


def build(arm: bpy.types.Object, meshes: list[str], reg: Registration) -> tuple[RigModel, list[str]]:
    """The RigModel of the scene at its current (neutral) pose, and the unsupported features found."""
    bpy.context.view_layer.update()
    reasons: list[str] = []
    controls = [c.name for c in reg.facial_controls]
    moving, special = _moving_bones(arm, controls)
    names = _bone_order(arm)
    index = {b: i for i, b in enumerate(names)}
    bones, pbones = arm.data.bones, arm.pose.bones
    parent = np.array([index[bones[b].parent.name] if bones[b].parent else -1 for b in names], np.int64)
    rest = np.stack([_m4(bones[b].matrix_local) for b in names])
    basis = np.stack([_m4(pbones[b].matrix_basis) for b in names])
    pose = np.stack([_m4(pbones[b].matrix) for b in names])
    fixed = np.array([b in special for b in names], bool)
    bad = sorted(b for b in special if b in moving)
    if bad:
        kinds = sorted({t for b in bad for k in special[b] for t in k.removeprefix("constraints ").split(", ")})
        reasons.append(f"{len(bad)} bone(s) moved by the facial controls follow constraints or drivers "
                       f"({', '.join(kinds)}) "
                       f"(e.g. {', '.join(bad[:4])}): linear blend skinning of the bones' own channels cannot "
                       "reproduce them")
    odd = [b for b in names if b in moving and b not in special
           and (not bones[b].use_inherit_rotation or not bones[b].use_local_location or bones[b].inherit_scale != "FULL")]
    if odd:
        reasons.append(f"bone(s) moved by the controls do not inherit rotation/scale fully or use non-local "
                       f"location: {', '.join(odd[:4])}")
    for fc in _drivers(arm):
        if not _BONE_PATH.match(fc.data_path):
            reasons.append(f"armature {arm.name!r} has drivers on {fc.data_path}")
            break

    deform = {b.name for b in bones if b.use_deform}
    arm_world = _m4(arm.matrix_world)
    dg = bpy.context.evaluated_depsgraph_get()
    mesh_world, offsets, rest_co, w_idx, w_val = [], [0], [], [], []
    key_names, key_mesh, key_neutral, key_range, key_vertex, key_delta, key_offsets = [], [], [], [], [], [], [0]
    weighted_bones: set[str] = set()
    listed = {}
    for sk in reg.shape_keys:
        listed.setdefault(sk.mesh, set()).add(sk.name)
    for mi, name in enumerate(meshes):
        obj = bpy.data.objects[name]
        mods = [md for md in obj.modifiers if md.show_viewport or md.show_render]
        arms = [md for md in mods if md.type == "ARMATURE"]
        if len(arms) != 1 or arms[0].object != arm:
            reasons.append(f"mesh {name!r}: {len(arms)} Armature modifiers (or one on another armature)")
        for md in arms:
            for attr, what in (("use_deform_preserve_volume", "preserve volume (dual quaternion skinning)"),
                               ("use_multi_modifier", "multi modifier"), ("use_bone_envelopes", "bone envelopes")):
                if getattr(md, attr, False):
                    reasons.append(f"mesh {name!r}: Armature modifier uses {what}")
            if not md.use_vertex_groups:
                reasons.append(f"mesh {name!r}: Armature modifier does not use vertex groups")
            if md.vertex_group:
                reasons.append(f"mesh {name!r}: Armature modifier is masked by vertex group {md.vertex_group!r}")
        others = [md for md in mods if md.type != "ARMATURE"]
        if others:
            reasons.append(f"mesh {name!r}: other modifiers ({', '.join(f'{m.type} {m.name!r}' for m in others[:4])})")
        if obj.parent == arm and obj.parent_type == "BONE" and obj.parent_bone in moving:
            reasons.append(f"mesh {name!r} is parented to bone {obj.parent_bone!r}, which the controls move")
        if _drivers(obj):
            reasons.append(f"mesh {name!r} has drivers on the object")
        mesh_world.append(_m4(obj.evaluated_get(dg).matrix_world))
        _, mix, keys = _shape_key_mix(obj, listed.get(name, set()), reasons)
        n = len(obj.data.vertices)
        # weights: deform-bone groups only, summed per bone, normalised by the total (Blender's rule)
        groups = {g.index: index[g.name] for g in obj.vertex_groups if g.name in deform and g.name in index}
        rows: list[dict[int, float]] = [dict() for _ in range(n)]
        for v in obj.data.vertices:
            r = rows[v.index]
            for g in v.groups:
                bi = groups.get(g.group)
                if bi is not None and g.weight > 0:
                    r[bi] = r.get(bi, 0.0) + g.weight
        k = max((len(r) for r in rows), default=0)
        idx = np.zeros((n, max(k, 1)), np.int64)
        val = np.zeros((n, max(k, 1)), np.float64)
        for vi, r in enumerate(rows):
            total = sum(r.values())
            if total > ZERO_WEIGHT:
                for j, (bi, w) in enumerate(sorted(r.items())):
                    idx[vi, j], val[vi, j] = bi, w / total
                    weighted_bones.add(names[bi])
        w_idx.append(idx)
        w_val.append(val)
        rest_co.append(mix)
        base = offsets[-1]
        for kname, (delta, value, rng) in keys.items():
            moved = np.flatnonzero(np.abs(delta).max(axis=1) > 0)
            key_names.append(f"{name}/{kname}")
            key_mesh.append(mi)
            key_neutral.append(value)
            key_range.append(rng)
            key_vertex.append(moved + base)
            key_delta.append(delta[moved])
            key_offsets.append(key_offsets[-1] + len(moved))
        offsets.append(base + n)
    bb = sorted(b for b in weighted_bones if bones[b].bbone_segments > 1)
    if bb:
        reasons.append(f"B-bones with weights (bbone_segments > 1): {', '.join(bb[:4])}")
    k = max((a.shape[1] for a in w_idx), default=1)
    pad = lambda a: np.pad(a, ((0, 0), (0, k - a.shape[1])))  # noqa: E731
    model = RigModel(
        bone_names=np.array(names, np.str_), bone_parent=parent, bone_rest=rest, bone_basis=basis, bone_pose=pose,
        bone_fixed=fixed, armature_world=arm_world, mesh_names=np.array(meshes, np.str_),
        mesh_world=np.stack(mesh_world).reshape(-1, 4, 4), mesh_offsets=np.array(offsets, np.int64),
        rest_co=np.concatenate(rest_co).reshape(-1, 3) if rest_co else np.zeros((0, 3)),
        weight_index=np.concatenate([pad(a) for a in w_idx]) if w_idx else np.zeros((0, 1), np.int64),
        weight_value=np.concatenate([pad(a) for a in w_val]) if w_val else np.zeros((0, 1)),
        key_names=np.array(key_names, np.str_), key_mesh=np.array(key_mesh, np.int64),
        key_neutral=np.array(key_neutral, np.float64), key_range=np.array(key_range, np.float64).reshape(-1, 2),
        key_offsets=np.array(key_offsets, np.int64),
        key_vertex=np.concatenate(key_vertex) if key_vertex else np.zeros(0, np.int64),
        key_delta=np.concatenate(key_delta).reshape(-1, 3) if key_delta else np.zeros((0, 3)))
    model.validate()
    return model, reasons


def channels_at(control, d) -> tuple[mathutils.Vector, mathutils.Quaternion]:
    """(location, unit rotation quaternion) of a FacialControl moved by d = 3 location deltas and 3 Euler XYZ
    degrees from its neutral channels, as the trainer's ControlSpace maps them (location = neutral + d,
    rotation = q_neutral * q(Euler XYZ d))."""
    nt = control.neutral
    q = mathutils.Quaternion(nt.rotation_quaternion) @ mathutils.Euler(np.radians(d[3:]), "XYZ").to_quaternion()
    q.normalize()
    return mathutils.Vector(nt.location) + mathutils.Vector(d[:3]), q


def random_poses(reg: Registration, n: int, seed: int = CHECK_SEED) -> list[tuple[dict, dict]]:
    """n seeded random poses: ({control: (location, rotation_quaternion)}, {"MESH/KEY": value}); the first is
    the neutral pose. Deltas as the trainer's ControlSpace maps them (location = neutral + d,
    rotation = q_neutral * q(Euler XYZ d))."""
    rng = np.random.default_rng(seed)
    out = [({}, {})]
    for _ in range(n):
        bones = {}
        for c in reg.facial_controls:
            ss = c.search_space
            lo = np.array([r[0] for r in ss.location] + [r[0] for r in ss.rotation_euler_deg])
            hi = np.array([r[1] for r in ss.location] + [r[1] for r in ss.rotation_euler_deg])
            bones[c.name] = channels_at(c, lo + rng.uniform(0, 1, 6) * (hi - lo))
        keys = {f"{sk.mesh}/{sk.name}": float(rng.uniform(sk.range[0], sk.range[1])) for sk in reg.shape_keys}
        out.append((bones, keys))
    return out


def model_at(model: RigModel, pose_bones, key_values: dict[str, float]) -> np.ndarray:
    """(V, 3) world vertices of `model` at the bones' `matrix_basis` and the "MESH/KEY" values it models."""
    basis = np.stack([_m4(pose_bones[b].matrix_basis) for b in model.bones])
    keys = set(model.shape_keys)
    return np.concatenate(evaluate(model, basis, {k: float(v) for k, v in key_values.items() if k in keys}))


def check(model: RigModel, arm, meshes: list[str], reg: Registration, n_poses: int = CHECK_POSES,
          seed: int = CHECK_SEED) -> float:
    """Max |Blender - model| (metres) over the neutral pose and n random poses; restores the neutral pose."""
    pbones = arm.pose.bones
    keyblocks = {}
    for sk in reg.shape_keys:
        obj = bpy.data.objects.get(sk.mesh)
        kb = obj.data.shape_keys.key_blocks.get(sk.name) if obj and obj.data.shape_keys else None
        if kb is not None:
            keyblocks[f"{sk.mesh}/{sk.name}"] = kb
    saved = {c.name: (pbones[c.name].location.copy(), pbones[c.name].rotation_quaternion.copy())
             for c in reg.facial_controls}
    saved_keys = {k: kb.value for k, kb in keyblocks.items()}
    worst = 0.0
    try:
        for bones, keys in random_poses(reg, n_poses, seed):
            for name, (loc, q) in bones.items():
                pbones[name].location, pbones[name].rotation_quaternion = loc, q
            for k, v in keys.items():
                if k in keyblocks:
                    keyblocks[k].value = v
            got = evaluated_positions(meshes)
            want = model_at(model, pbones, {k: kb.value for k, kb in keyblocks.items()})
            if got.shape != want.shape:
                return math.inf
            worst = max(worst, float(np.linalg.norm(got - want, axis=1).max(initial=0.0)))
    finally:
        for name, (loc, q) in saved.items():
            pbones[name].location, pbones[name].rotation_quaternion = loc, q
        for k, v in saved_keys.items():
            keyblocks[k].value = v
        evaluated_positions(meshes)
    return worst


def export_and_check(folder: str | Path, reg: Registration) -> RigModelCheck:
    """Write folder/rig_model.npz from the loaded scene and return the check (registration.json rig_model)."""
    arm = bpy.data.objects[reg.rig.armature]
    meshes = list(getattr(reg, "skinned_meshes", None) or [])
    model, reasons = build(arm, meshes, reg)
    model.save(folder)
    err = check(model, arm, meshes, reg)
    face = float(getattr(reg, "face_height", 0.0) or 0.0)
    tol = max(EXACT_ABS, EXACT_REL * face)
    if err > tol:
        reasons.append(f"the model differs from Blender's evaluated mesh by {err:.3g} m on random poses "
                       f"(tolerance {tol:.3g} m)")
    exact = not reasons
    return RigModelCheck(exact=exact, max_error=err if math.isfinite(err) else 1e9, tolerance=tol,
                         reason=None if exact else "; ".join(grouped(reasons)))


def grouped(reasons: list[str]) -> list[str]:
    """Reasons of the form "mesh 'NAME': what" that several meshes share, said once, naming up to 3 meshes."""
    meshes: dict[str, list[str]] = {}  # what -> the meshes it was said of, in the order first said
    for r in reasons:
        m = re.fullmatch(r"mesh ('[^']*'|\"[^\"]*\"): (.*)", r)
        meshes.setdefault(m.group(2) if m else r, []).extend([m.group(1)] if m else [])
    out = []
    for key, names in meshes.items():
        more = f" and {len(names) - 3} more" if len(names) > 3 else ""
        out.append(f"mesh {names[0]}: {key}" if len(names) == 1 else
                   f"meshes {', '.join(names[:3])}{more}: {key}" if names else key)
    return out
