"""Run by test_skin_pattern.py in a subprocess: REG_DIR -> one JSON line comparing the colour attribute
baked into scene.blend with the skin pattern recomputed from registration.json `render.skin_pattern` alone,
written here from skin_pattern.py's docstring (not by calling it)."""

import json
import sys

import bpy
import numpy as np

from rigfit_renderer.engine import BlenderEngine

folder = sys.argv[1]
reg = BlenderEngine().load(folder)
sp = reg.render.skin_pattern
rng = np.random.default_rng(sp.seed)
dirs = rng.normal(size=(24, 3))
dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
lengths = sp.wavelength * reg.model_extra["face_height"] * rng.uniform(0.7, 1.4, size=24)
phases = rng.uniform(0, 2 * np.pi, size=24)
worst, corners, objects, spread = 0.0, 0, [], []
for ob in bpy.data.objects:
    if ob.type != "MESH" or ob.hide_render:
        continue
    me = ob.data
    attr = me.color_attributes.get(sp.attribute)
    objects.append({"name": ob.name, "has": attr is not None,
                    "rendered": attr is not None and me.color_attributes.render_color_index
                    == list(me.color_attributes).index(attr)})
    if attr is None:
        continue
    got = np.zeros(len(me.loops) * 4, np.float32)
    attr.data.foreach_get("color", got)
    got = got.reshape(-1, 4)
    want = []
    for poly in me.polygons:
        slot = ob.material_slots[poly.material_index] if len(ob.material_slots) else None
        base = np.array(slot.material.diffuse_color[:3]) if slot and slot.material else np.full(3, 0.8)
        for li in poly.loop_indices:
            p = np.array(ob.matrix_world @ me.vertices[me.loops[li].vertex_index].co)
            waves = sum(np.sin(2 * np.pi / lengths[k] * dirs[k] @ p + phases[k]) for k in range(24))
            n = np.clip(waves / np.sqrt(12), -2, 2)
            want.append([*(base * np.clip(1 + sp.amplitude * n, 0, 3)), 1.0])
            spread.append(n)
    worst = max(worst, float(np.abs(got - np.array(want)).max()))
    corners += len(want)
print(json.dumps({"worst": worst, "corners": corners, "objects": objects, "color_type": reg.render.color_type,
                  "noise_std": float(np.std(spread)), "noise_absmax": float(np.abs(spread).max())}))
