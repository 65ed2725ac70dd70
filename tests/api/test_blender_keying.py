"""The add-on's keying (clients/blender/rigfit_blender/keying.py) in a real bpy subprocess, on a rig built there:
an armature deforming a mesh with a shape key. Shape keys get value keys on the mesh's Key (clamped to the
slider), frame numbers follow the scene's rate from its current frame, the earlier action is kept, and an
unknown bone is a one-line error.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import REPO

SCRIPT = r"""
import importlib.util, json, sys
import bpy
spec = importlib.util.spec_from_file_location("keying", sys.argv[1])
keying = importlib.util.module_from_spec(spec); spec.loader.exec_module(keying)
for o in list(bpy.data.objects):
    bpy.data.objects.remove(o)
arm_data = bpy.data.armatures.new("A")
arm = bpy.data.objects.new("Rig", arm_data)
bpy.context.scene.collection.objects.link(arm)
bpy.context.view_layer.objects.active = arm
bpy.ops.object.mode_set(mode="EDIT")
b = arm_data.edit_bones.new("Jaw"); b.head, b.tail = (0, 0, 0), (0, 0, 1)
bpy.ops.object.mode_set(mode="OBJECT")
bpy.ops.mesh.primitive_cube_add()
face = bpy.context.active_object; face.name = "Face"
face.modifiers.new("Armature", "ARMATURE").object = arm
face.shape_key_add(name="Basis"); smile = face.shape_key_add(name="Smile"); smile.slider_max = 0.8
arm.pose.bones["Jaw"].keyframe_insert("location", frame=1)
arm.animation_data.action.name = "before"
scene = bpy.context.scene
scene.render.fps, scene.render.fps_base = 30, 1
scene.frame_current = 10
doc = json.loads(sys.argv[2])
try:
    keying.key_animation(arm, {**doc, "frames": [{"bones": {"Nope": {}}}]}, scene, "bad")
    bad = ""
except keying.KeyingError as e:
    bad = str(e)
action = keying.key_animation(arm, doc, scene, "rigfit test")
curves = {}
for a in bpy.data.actions:
    for layer in a.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                for fc in bag.fcurves:
                    curves[f"{a.name}|{bag.slot.identifier}|{fc.data_path}|{fc.array_index}"] = [list(k.co) for k in fc.keyframe_points]
print("RESULT " + json.dumps({"bad": bad, "curves": curves, "assigned": arm.animation_data.action.name,
                              "key_action": face.data.shape_keys.animation_data.action.name,
                              "before_fake_user": bpy.data.actions["before"].use_fake_user,
                              "rotation_mode": arm.pose.bones["Jaw"].rotation_mode}))
"""

DOC = {"format": "rigfit.animation/1", "armature": "Rig", "fps": 24, "start_frame": 5,
       "frames": [{"frame": 5, "bones": {"Jaw": {"location": [0, 0.1, 0], "rotation_quaternion": [1, 0, 0, 0]}},
                   "shape_keys": {"Face/Smile": 0.5}},
                  {"frame": 9, "bones": {"Jaw": {"location": [0, 0.2, 0], "rotation_quaternion": [-0.8, 0, 0.6, 0]}},
                   "shape_keys": {"Face/Smile": 1.0}}]}


@pytest.fixture(scope="module")
def result():
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(REPO / "clients/blender/rigfit_blender/keying.py"),
                           json.dumps(DOC)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def test_frames_follow_the_scene_rate_from_the_current_frame(result):
    keys = result["curves"]['rigfit test|OBRig|pose.bones["Jaw"].location|1']
    assert keys == [[10.0, pytest.approx(0.1)], [10 + 4 * 30 / 24, pytest.approx(0.2)]]
    assert result["assigned"] == "rigfit test" and result["rotation_mode"] == "QUATERNION"


def test_quaternions_are_sign_aligned(result):
    w = [v for _, v in result["curves"]['rigfit test|OBRig|pose.bones["Jaw"].rotation_quaternion|0']]
    y = [v for _, v in result["curves"]['rigfit test|OBRig|pose.bones["Jaw"].rotation_quaternion|2']]
    assert w == [1.0, pytest.approx(0.8)] and y == [0.0, pytest.approx(-0.6)]  # the same rotation, short path


def test_shape_keys_are_keyed_on_the_mesh_key_clamped(result):
    slot = next(k for k in result["curves"] if 'key_blocks["Smile"].value' in k)
    assert slot.startswith("rigfit test|KE"), slot  # the same new action, the Key's own slot
    assert [v for _, v in result["curves"][slot]] == [pytest.approx(0.5), pytest.approx(0.8)]  # slider_max 0.8
    assert result["key_action"] == "rigfit test"


def test_the_earlier_action_is_kept_and_unknown_bones_are_refused(result):
    assert result["before_fake_user"] is True
    assert any(k.startswith("before|OBRig|") for k in result["curves"])
    assert "no bone 'Nope'" in result["bad"] and "\n" not in result["bad"]
