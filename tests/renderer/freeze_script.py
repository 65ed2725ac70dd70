"""Helper for test_impact_freeze.py (runs in its own process): render one vertex-map frame of a registration
(random per-vertex values in R, G, B) from the live rig and again after `impact.freeze`; print RESULT {json}
with whether the pixels are identical, how many pixels are lit, and the render times.

Usage: python freeze_script.py REG_DIR
"""

import json
import sys
import time

import bpy
import numpy as np

from rigfit_renderer import impact
from rigfit_renderer.engine import BlenderEngine
from rigfit_renderer.render import render_raw16


def frame(scene, meshes, values) -> tuple[np.ndarray, float]:
    for name in meshes:
        data = bpy.data.objects[name].data
        rgba = np.ones((len(data.vertices), 4), np.float32)
        rgba[:, :3] = values[name]
        data.color_attributes[impact.ATTR].data.foreach_set("color", rgba.ravel())
        data.update()
    render_raw16(scene)  # warm
    t0 = time.perf_counter()
    img = render_raw16(scene)
    return img, time.perf_counter() - t0


def main(folder: str) -> None:
    engine = BlenderEngine()
    reg = engine.load(folder)
    scene = bpy.context.scene
    rng = np.random.default_rng(0)
    meshes = [m for m in reg.model_extra["skinned_meshes"]]
    values = {m: rng.random((len(bpy.data.objects[m].data.vertices), 3)).astype(np.float32) for m in meshes}
    impact._prepare(scene)
    live, t_live = frame(scene, meshes, values)
    impact.freeze(scene)
    impact._prepare(scene)
    baked, t_baked = frame(scene, meshes, values)
    armatures_hidden = all(o.hide_render for o in scene.objects if o.type == "ARMATURE")
    print("RESULT " + json.dumps({"identical": bool(np.array_equal(live, baked)), "lit": int((live > 0).any(2).sum()),
                                  "live_s": t_live, "baked_s": t_baked, "armatures_hidden": armatures_hidden,
                                  "modifiers": sum(len(bpy.data.objects[m].modifiers) for m in meshes)}))


if __name__ == "__main__":
    main(sys.argv[1])
