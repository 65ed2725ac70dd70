"""Rig variants for the rig zoo and the registration tests: the same character, one assumption broken.

    python -m rigfit_renderer.variants RIG VARIANT OUT   (OUT: .blend; .fbx / .glb for the round trips)

Each variant keeps the character's look (the same face in the same place in the world, unless the variant is
about size) and changes one thing a rig from another pipeline may do differently:

| variant | what changes |
|---|---|
| `units:S` | bone and mesh data in units of S metres under an armature object scale S (FBX in cm: S = 0.01) |
| `applied:S` | the whole character S times its size, applied (object scale 1) |
| `rotated` | the data rotated -90 deg about X under an armature object rotated +90 deg (a Y-up export) |
| `parent_empty` | an empty of scale 0.1 above the armature, the data 10x (a parent empty with units) |
| `posed` | the neutral is a pose away from rest (face bones turned a few degrees, not reset to rest) |
| `jaw_children` | the jaw's weights moved to a new child bone: the jaw carries none and moves the face through it |
| `no_head_name` | every bone whose name says "head" renamed: the head must be found by structure |
| `no_textures` | every image texture points at a file that is not there |
| `bone_parented` | each mesh weighted wholly to one bone (eyeballs) parented to that bone instead of skinned |
| `eye_shell` | over each mesh weighted wholly to one eye bone, a see-through black shell 6% larger (a cornea) |
| `subdivision` | a Subdivision Surface modifier after each mesh's Armature modifier (more vertices evaluated) |
| `preserve_volume` | the Armature modifiers skin with dual quaternions (Blender's "Preserve Volume"): not LBS |
| `fbx`, `gltf` | an export through Blender's FBX / glTF exporter (OUT's suffix) |
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import bpy
import mathutils
import numpy as np

from . import naming, structure
from .importer import import_rig
from .rigdata import bone_tree, mesh_weights

VARIANTS = ("units", "applied", "rotated", "parent_empty", "posed", "jaw_children", "no_head_name", "no_textures",
            "preserve_volume", "subdivision", "bone_parented", "eye_shell", "fbx", "gltf")


def _objects(arm, meshes):
    return [arm, *(bpy.data.objects[m] for m in meshes if bpy.data.objects[m].parent is None)]


def _transform_data(arm, meshes, m: mathutils.Matrix, world: float = 1.0) -> None:
    """Apply `m` (about the world origin) to the armature and its meshes' DATA; world placement unchanged
    afterwards only when the caller puts the inverse back as an object transform (else `world`: the factor
    the world's lengths end up scaled by)."""
    for o in _objects(arm, meshes):
        o.matrix_world = m @ o.matrix_world
    bpy.context.view_layer.update()
    s = arm.matrix_basis.to_scale()[0]  # what the apply bakes into the bones (uniform; not a parent's scale)
    bpy.ops.object.select_all(action="DESELECT")
    for o in [arm, *(bpy.data.objects[n] for n in meshes)]:
        o.select_set(True)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.transform_apply(location=False, rotation=True, scale=True)
    for pb in arm.pose.bones:  # Blender scales the bones but not the pose, whose locations are in bone units
        pb.location = pb.location * s
    _scale_constraint_lengths(arm, s, world)


# a constraint's lengths, by type, measured in its owner space: what Blender's apply-scale leaves in the old
# units (a control rig's Stretch To rest lengths: its neutral collapsed to a line at units:0.01); and
# STRETCH_TO's rest_length, in the armature's units (Blender divides the world distance by the owner's scale)
_LENGTHS = {"LIMIT_DISTANCE": ["distance"], "FLOOR": ["offset"], "SHRINKWRAP": ["distance"],
            "LIMIT_LOCATION": [f"{m}_{a}" for m in ("min", "max") for a in "xyz"]}


def _in_armature_units(con, arm) -> bool:
    if con.owner_space == "CUSTOM":
        return con.space_object == arm
    return con.owner_space != "WORLD"


def _scale_constraint_lengths(arm, s: float, world: float) -> None:
    """Multiply by `s` (what the apply baked into the bones) the lengths of the armature's bone constraints
    that are measured in its own units, and by `world` those measured in world space. A Transform or Action
    constraint that maps locations is refused: its ranges and actions are not rescaled."""
    if abs(s - 1.0) < 1e-12 and abs(world - 1.0) < 1e-12:
        return
    for pb in arm.pose.bones:
        for con in pb.constraints:
            if con.type == "STRETCH_TO" and con.rest_length > 0:
                con.rest_length *= s
                continue
            for attr in _LENGTHS.get(con.type, []):
                setattr(con, attr, getattr(con, attr) * (s if _in_armature_units(con, arm) else world))
            if (con.type == "TRANSFORM" and "LOCATION" in (con.map_from, con.map_to)) or \
                    (con.type == "ACTION" and con.transform_channel.startswith("LOCATION")):
                raise SystemExit(f"{pb.name}: a {con.type.lower()} constraint maps locations; this variant "
                                 "cannot rescale it")


def _units(arm, meshes, s: float) -> None:
    _transform_data(arm, meshes, mathutils.Matrix.Scale(1.0 / s, 4))
    for o in _objects(arm, meshes):
        o.matrix_world = mathutils.Matrix.Scale(s, 4) @ o.matrix_world


def _rotated(arm, meshes) -> None:
    r = mathutils.Matrix.Rotation(math.radians(-90), 4, "X")
    _transform_data(arm, meshes, r)
    for o in _objects(arm, meshes):
        o.matrix_world = r.inverted() @ o.matrix_world


def _parent_empty(arm, meshes) -> None:
    _transform_data(arm, meshes, mathutils.Matrix.Scale(10.0, 4))
    empty = bpy.data.objects.new("RigRoot", None)
    bpy.context.scene.collection.objects.link(empty)
    empty.scale = (0.1, 0.1, 0.1)
    for o in _objects(arm, meshes):  # no parent inverse: the empty's scale brings the 10x data back to size
        o.parent = empty
        o.matrix_parent_inverse.identity()


def _face_bones(arm, meshes) -> tuple[str, list[str]]:
    tree = bone_tree(arm)
    weighted = {b for mw in mesh_weights(arm, meshes) for i, b in enumerate(mw.bones) if mw.weights[:, i].max() > 0}
    try:
        head = naming.detect_head_bone(tree, weighted)
    except naming.HeadBoneNotFound:  # a rig without a head name: as registration finds its head first
        head = structure.head_by_face_parts(tree, weighted)
        if head is None:
            raise
    return head, [b for b in tree.descendants(head) if b in weighted and not naming.name_exclusion(b)]


def _posed(arm, meshes) -> None:
    _, face = _face_bones(arm, meshes)
    for i, b in enumerate(face[:8]):
        pb = arm.pose.bones[b]
        pb.rotation_mode = "QUATERNION"
        pb.rotation_quaternion = pb.rotation_quaternion @ mathutils.Quaternion((1, 0, 0), math.radians(4 + i % 3))


def _jaw_children(arm, meshes) -> None:
    head, face = _face_bones(arm, meshes)
    jaw = next((b for b in face if any(w in b.lower() for w in ("jaw", "chin", "mandible"))), None)
    if jaw is None:
        raise SystemExit(f"no jaw-like bone below {head!r}")
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    eb = arm.data.edit_bones[jaw]
    child = arm.data.edit_bones.new(jaw + "_skin")
    child.head, child.tail, child.roll, child.parent = eb.head.copy(), eb.tail.copy(), eb.roll, eb
    bpy.ops.object.mode_set(mode="OBJECT")
    arm.data.bones[jaw].use_deform = False
    for m in meshes:
        g = bpy.data.objects[m].vertex_groups.get(jaw)
        if g is not None:
            g.name = jaw + "_skin"


def _no_head_name(arm, meshes) -> None:
    for k, b in enumerate([b for b in arm.data.bones if naming.head_score(b.name) > 0]):
        old = b.name
        b.name = f"bone_{k:03d}"  # Blender renames the vertex groups with the bone
        for m in meshes:
            g = bpy.data.objects[m].vertex_groups.get(old)
            if g is not None:
                g.name = b.name


def _no_textures(arm, meshes) -> None:
    for img in bpy.data.images:
        if img.source == "FILE":
            if img.packed_file is not None:
                img.unpack(method="REMOVE")
            img.filepath = f"//missing_textures/{bpy.path.clean_name(img.name)}.png"


def _preserve_volume(meshes) -> None:
    for m in meshes:
        for md in bpy.data.objects[m].modifiers:
            if md.type == "ARMATURE":
                md.use_deform_preserve_volume = True


def _subdivision(meshes) -> None:
    for m in meshes:
        md = bpy.data.objects[m].modifiers.new("Subdivision", "SUBSURF")
        md.levels = md.render_levels = 1


def _rigid_parts(arm, meshes, what: str = "") -> list[tuple]:
    """(mesh object, bone) of each mesh without shape keys weighted wholly to one bone (eyeballs) whose name
    holds `what`; none: SystemExit."""
    parts = []
    for mw in mesh_weights(arm, meshes):
        whole = [b for i, b in enumerate(mw.bones) if np.all(mw.weights[:, i] > 1 - 1e-6)]
        obj = bpy.data.objects[mw.mesh]
        if whole and what in whole[0].lower() and obj.data.shape_keys is None:
            parts.append((obj, whole[0]))
    if not parts:
        raise SystemExit(f"no mesh is weighted to one {what + ' ' if what else ''}bone alone")
    return parts


def _bone_parented(arm, meshes) -> None:
    for obj, bone in _rigid_parts(arm, meshes):
        bpy.context.view_layer.update()
        world = obj.matrix_world.copy()
        for md in [m for m in obj.modifiers if m.type == "ARMATURE"]:
            obj.modifiers.remove(md)
        obj.vertex_groups.clear()
        obj.parent, obj.parent_type, obj.parent_bone = arm, "BONE", bone
        bpy.context.view_layer.update()
        obj.matrix_world = world


def _eye_shell(arm, meshes) -> None:
    mat = bpy.data.materials.new("rigfit_variant_cornea")
    mat.diffuse_color = (0.0, 0.0, 0.0, 0.2)
    mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    bsdf.inputs["Base Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    bsdf.inputs["Alpha"].default_value = 0.2
    for obj, _ in _rigid_parts(arm, meshes, "eye"):
        shell = obj.copy()  # the same weights and modifiers: it moves with the eyeball
        shell.data = obj.data.copy()
        shell.name = f"{obj.name}_cornea"
        for c in obj.users_collection:
            c.objects.link(shell)
        co = np.zeros(len(shell.data.vertices) * 3)
        shell.data.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        centre = co.mean(axis=0)
        shell.data.vertices.foreach_set("co", (centre + 1.06 * (co - centre)).ravel())
        shell.data.materials.clear()
        shell.data.materials.append(mat)
        shell.data.update()


def make_variant(rig: Path, variant: str, out: Path) -> None:
    name, _, arg = variant.partition(":")
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {variant!r}: one of {', '.join(VARIANTS)}")
    with tempfile.TemporaryDirectory(prefix="rigfit-variant-") as tmp:
        r = import_rig(rig, tmp)
        arm, meshes = r.armature_object, r.skinned_meshes
        if bpy.context.object and bpy.context.object.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        {"units": lambda: _units(arm, meshes, float(arg)),
         "applied": lambda: _transform_data(arm, meshes, mathutils.Matrix.Scale(float(arg), 4), float(arg)),
         "rotated": lambda: _rotated(arm, meshes), "parent_empty": lambda: _parent_empty(arm, meshes),
         "posed": lambda: _posed(arm, meshes), "jaw_children": lambda: _jaw_children(arm, meshes),
         "no_head_name": lambda: _no_head_name(arm, meshes), "no_textures": lambda: _no_textures(arm, meshes),
         "preserve_volume": lambda: _preserve_volume(meshes), "subdivision": lambda: _subdivision(meshes),
         "bone_parented": lambda: _bone_parented(arm, meshes), "eye_shell": lambda: _eye_shell(arm, meshes),
         "fbx": lambda: None, "gltf": lambda: None}[name]()
        bpy.context.view_layer.update()
        out.parent.mkdir(parents=True, exist_ok=True)
        if name == "fbx":
            bpy.ops.export_scene.fbx(filepath=str(out), add_leaf_bones=False, bake_anim=False)
        elif name == "gltf":
            bpy.ops.export_scene.gltf(filepath=str(out), export_format="GLB", export_animations=False)
        else:
            if name != "no_textures":
                try:
                    bpy.ops.file.pack_all()
                except RuntimeError:  # textures missing already: the variant keeps them missing
                    pass
            bpy.ops.wm.save_as_mainfile(filepath=str(out), check_existing=False, compress=False)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    make_variant(Path(argv[0]), argv[1], Path(argv[2]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
