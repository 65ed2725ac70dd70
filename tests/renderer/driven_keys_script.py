"""Run by test_rig_variants.py: the sample rig with shape keys on its skin: `Smile` (free), `Muted` (muted) and
`JawCorrective`, driven by the jaw bone's X rotation (a corrective).

Usage: python driven_keys_script.py SAMPLE_RIG.blend OUT.blend
"""

import sys

import bpy

bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
skin = bpy.data.objects["Skin"]
skin.shape_key_add(name="Basis")
for name in ("Smile", "Muted", "JawCorrective"):
    kb = skin.shape_key_add(name=name, from_mix=False)
    for i, v in enumerate(kb.data):
        if v.co.z < 1.56 and v.co.y < -0.03:  # the lower face, pushed forward
            v.co.y -= 0.01
skin.data.shape_keys.key_blocks["Muted"].mute = True
fc = skin.data.shape_keys.key_blocks["JawCorrective"].driver_add("value")
var = fc.driver.variables.new()
var.type = "TRANSFORMS"
var.targets[0].id = bpy.data.objects["Armature"]
var.targets[0].bone_target = "jaw"
var.targets[0].transform_type = "ROT_X"
var.targets[0].rotation_mode = "XYZ"
var.targets[0].transform_space = "LOCAL_SPACE"
var.name = "jaw"
fc.driver.expression = "jaw * 3"
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
