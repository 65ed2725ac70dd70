"""Run by test_rig_model_blender.py in a subprocess: a small synthetic rig that exercises Blender's Armature
modifier rules (weight normalisation, zero and tiny totals, non-deform and bone-less groups, object
transforms, shape keys with a vertex group), then unsupported features one at a time. Prints one JSON line."""

import json
import math
from types import SimpleNamespace

import bpy
import mathutils

from rigfit_renderer.rig_model_export import build, check

bpy.ops.wm.read_factory_settings(use_empty=True)
arm_data = bpy.data.armatures.new("Rig")
arm = bpy.data.objects.new("Rig", arm_data)
bpy.context.scene.collection.objects.link(arm)
arm.matrix_world = mathutils.Matrix.Translation((0.3, -0.2, 0.1)) @ mathutils.Matrix.Rotation(0.4, 4, "Z")
bpy.context.view_layer.objects.active = arm
bpy.ops.object.mode_set(mode="EDIT")
root = arm_data.edit_bones.new("Root"); root.head, root.tail = (0, 0, 0), (0, 0, 0.5)
jaw = arm_data.edit_bones.new("Jaw"); jaw.head, jaw.tail, jaw.parent = (0, 0, 0.5), (0, -0.4, 0.4), root
helper = arm_data.edit_bones.new("Helper"); helper.head, helper.tail, helper.parent = (0.2, 0, 0.5), (0.2, 0, 0.7), root
helper.use_deform = False
bpy.ops.object.mode_set(mode="OBJECT")
arm.pose.bones["Jaw"].rotation_mode = "QUATERNION"
arm.pose.bones["Jaw"].rotation_quaternion = mathutils.Quaternion((1, 0, 0), 0.1)  # neutral is not rest

me = bpy.data.meshes.new("Face")
verts = [(x * 0.1, -0.3, 0.3 + z * 0.1) for x in range(4) for z in range(3)]
me.from_pydata(verts, [], [])
obj = bpy.data.objects.new("Face", me)
bpy.context.scene.collection.objects.link(obj)
obj.matrix_world = mathutils.Matrix.Translation((0.05, 0.1, -0.02)) @ mathutils.Matrix.Rotation(-0.3, 4, "X")
g_root, g_jaw, g_help, g_ghost = (obj.vertex_groups.new(name=n) for n in ("Root", "Jaw", "Helper", "Ghost"))
g_key = obj.vertex_groups.new(name="KeyMask")
# vertex 0: no groups; 1: tiny total 5e-5 (Blender: stays at rest); 2: 5e-4 (normalised to full jaw);
# 3: 0.3 + 0.3 unnormalised; 4: non-deform Helper 1.0 + Jaw 0.5; 5: bone-less group only; 6..: ordinary
g_jaw.add([1], 5e-5, "REPLACE"); g_jaw.add([2], 5e-4, "REPLACE")
g_root.add([3], 0.3, "REPLACE"); g_jaw.add([3], 0.3, "REPLACE")
g_help.add([4], 1.0, "REPLACE"); g_jaw.add([4], 0.5, "REPLACE")
g_ghost.add([5], 1.0, "REPLACE")
for i in range(6, len(verts)):
    g_jaw.add([i], (i - 5) / 7, "REPLACE"); g_root.add([i], 1 - (i - 5) / 7, "REPLACE")
g_key.add(list(range(0, len(verts), 2)), 0.5, "REPLACE")
obj.shape_key_add(name="Basis")
kb = obj.shape_key_add(name="Open")
for i, p in enumerate(kb.data):
    p.co = p.co + mathutils.Vector((0.0, 0.02 * i, -0.01))
kb.vertex_group = "KeyMask"
kb.value = 0.25
mod = obj.modifiers.new("Armature", "ARMATURE")
mod.object = arm

ss = SimpleNamespace(location=[(-0.05, 0.05)] * 3, rotation_euler_deg=[(-40, 40)] * 3)
pb = arm.pose.bones["Jaw"]
ctrl = SimpleNamespace(name="Jaw", search_space=ss,
                       neutral=SimpleNamespace(location=tuple(pb.location), rotation_quaternion=tuple(pb.rotation_quaternion)))
reg = SimpleNamespace(facial_controls=[ctrl], shape_keys=[SimpleNamespace(mesh="Face", name="Open", range=(0.0, 1.0))])


def run():
    model, reasons = build(arm, ["Face"], reg)
    return {"max_error": check(model, arm, ["Face"], reg, n_poses=6), "reasons": reasons,
            "weights_row_sums": [round(float(s), 9) for s in model.weight_value.sum(axis=1)]}


out = {"plain": run()}
mod.use_deform_preserve_volume = True
out["preserve_volume"] = run()
mod.use_deform_preserve_volume = False
c = pb.constraints.new("COPY_ROTATION"); c.target, c.subtarget = arm, "Helper"
out["constraint"] = run()
pb.constraints.remove(c)
obj.modifiers.new("Displace", "DISPLACE")
out["other_modifier"] = run()
print("RESULT " + json.dumps(out))
