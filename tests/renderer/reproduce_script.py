"""Run in a subprocess by test_registration.py: rebuild neutral.png from registration.json alone.

Usage: python reproduce_script.py RIG.glb REG_DIR OUT.png
Imports the rig with Blender's own glTF importer (not rigfit's importer), hides meshes that are not
skinned, and sets up a camera and Workbench exactly as registration.json's `camera` and `render`
describe (docs/contract.md conventions). Writes the render as PNG.
"""

import json
import sys

import bpy
import mathutils

rig, reg_dir, out = sys.argv[1:4]
reg = json.load(open(f"{reg_dir}/registration.json"))
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=rig)
for o in bpy.data.objects:
    if o.type == "MESH" and not any(m.type == "ARMATURE" for m in o.modifiers):
        o.hide_render = True
sc = bpy.context.scene
cam_d = reg["camera"]
cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
sc.collection.objects.link(cam)
sc.camera = cam
cam.data.type = cam_d["type"]
cam.data.ortho_scale = cam_d["ortho_scale"]
cam.data.clip_start, cam.data.clip_end = cam_d["clip"]
cam.data.sensor_fit = "AUTO"
cam.matrix_world = mathutils.Matrix(cam_d["matrix_world"])
sc.render.resolution_x, sc.render.resolution_y = cam_d["resolution"]
sc.render.resolution_percentage = 100
r = reg["render"]
# RIGFIT_OFFSCREEN draws Workbench's shading itself: Workbench reproduces it (within render.offscreen_check)
sc.render.engine = "BLENDER_WORKBENCH" if r["engine"] == "RIGFIT_OFFSCREEN" else r["engine"]
sc.display.shading.light = r["light"]
sc.display.shading.color_type = r["color_type"]
sc.display.render_aa = r["aa"]
sc.display.shading.show_cavity = r.get("cavity", False)
sc.display.shading.show_specular_highlight = r.get("specular", True)
sc.display.shading.show_object_outline = False
sc.display.shading.show_shadows = False
sc.display.shading.background_type = "WORLD"
sc.world = sc.world or bpy.data.worlds.new("w")
sc.world.color = r["background"]
sc.view_settings.view_transform = r.get("view_transform", "Standard")
sc.view_settings.look = "None"
sc.render.image_settings.file_format = "PNG"
sc.render.image_settings.color_mode = "RGB"
sc.render.image_settings.color_depth = "8"
bpy.ops.render.render()
bpy.data.images["Render Result"].save_render(out)
