"""Meshes an armature moves without an Armature modifier: parented to a bone (eyeballs, teeth, a hat: rigid
parts that move with their bone), or to the armature itself as its deform parent (Blender's old "virtual"
Armature modifier, parent type ARMATURE).

rigfit sees a character through the meshes the armature skins (weights, probes, the rig model). A mesh
parented to a bone has no Armature modifier, so its bone (an eye bone, most often) moved nothing rigfit could
see and was left out of the facial controls. `skin_rigid_children(arm)` runs on the imported scene and makes
each such mesh skinned instead, with the same motion at every pose: its vertices in the armature's rest
space, all of them weighted 1 to the bone, under an Armature modifier, the object at the armature's place.
Skipped (left as they are): meshes with child objects (they follow the bone through it), meshes that already
have an Armature modifier, that hold vertex groups of other deform bones, or whose bone carries weights of
other meshes while it does not deform, and every mesh of an armature whose modifiers use bone envelopes (a
bone made deforming would move them). `add_deform_modifiers()`
gives each mesh with an armature deform parent the Armature modifier Blender evaluates for it (vertex groups)
and makes the parent a plain object parent: the same deformation, now visible as a skinned mesh. The
studio's scene is not touched: the animation rigfit writes moves bones.
"""

from __future__ import annotations

import bpy
import mathutils


def _weighted_elsewhere(arm, bone: str, skip) -> bool:
    for o in bpy.data.objects:
        if o is skip or o.type != "MESH" or not any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers):
            continue
        g = o.vertex_groups.get(bone)
        if g is not None and any(x.group == g.index and x.weight > 0 for v in o.data.vertices for x in v.groups):
            return True
    return False


def add_deform_modifiers() -> list[str]:
    """Meshes with an armature deform parent get its Armature modifier (module docstring); returns a warning."""
    done = []
    for obj in bpy.data.objects:
        if (obj.type != "MESH" or obj.parent is None or obj.parent.type != "ARMATURE" or obj.parent_type != "ARMATURE"
                or any(m.type == "ARMATURE" for m in obj.modifiers)):
            continue
        md = obj.modifiers.new("Armature", "ARMATURE")
        md.object, md.use_vertex_groups, md.use_bone_envelopes = obj.parent, True, False
        obj.modifiers.move(len(obj.modifiers) - 1, 0)
        obj.parent_type = "OBJECT"
        done.append(obj.name)
    bpy.context.view_layer.update()
    if not done:
        return []
    return [f"meshes deformed through their armature parent (no Armature modifier) get one: {', '.join(done[:6])}"
            f"{' and more' if len(done) > 6 else ''}"]


def skin_rigid_children(arm) -> list[str]:
    """Skin the meshes parented to bones of `arm` (module docstring); returns the warnings."""
    if any(m.type == "ARMATURE" and m.object == arm and m.use_bone_envelopes
           for o in bpy.data.objects if o.type == "MESH" for m in o.modifiers):
        return []
    bpy.context.view_layer.update()
    deform = {b.name for b in arm.data.bones if b.use_deform}
    done = []
    for obj in [o for o in bpy.data.objects if o.type == "MESH" and o.parent == arm and o.parent_type == "BONE"]:
        name = obj.parent_bone
        if (name not in arm.data.bones or obj.children or any(m.type == "ARMATURE" for m in obj.modifiers)
                or any(g.name in deform and g.name != name for g in obj.vertex_groups)
                or (name not in deform and _weighted_elsewhere(arm, name, obj))):
            continue
        pose, rest = arm.pose.bones[name].matrix, arm.data.bones[name].matrix_local
        to_rest = rest @ pose.inverted() @ arm.matrix_world.inverted() @ obj.matrix_world  # data -> rest space
        if obj.data.users > 1:
            obj.data = obj.data.copy()
        obj.data.transform(to_rest, shape_keys=True)
        obj.parent, obj.parent_type = arm, "OBJECT"
        obj.matrix_parent_inverse = mathutils.Matrix.Identity(4)
        obj.matrix_basis = mathutils.Matrix.Identity(4)
        group = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
        group.add(range(len(obj.data.vertices)), 1.0, "REPLACE")
        arm.data.bones[name].use_deform = True
        deform.add(name)
        md = obj.modifiers.new("Armature", "ARMATURE")
        md.object = arm
        obj.modifiers.move(len(obj.modifiers) - 1, 0)
        done.append(f"{obj.name} ({name})")
    bpy.context.view_layer.update()
    if not done:
        return []
    return [f"meshes parented to a bone are skinned to it, rigidly, for fitting: {', '.join(done[:6])}"
            f"{' and more' if len(done) > 6 else ''}"]
