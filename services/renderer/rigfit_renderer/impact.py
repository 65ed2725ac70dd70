"""Impact maps: each control's own normalised vertex weights seen from the registration camera.

Method (no weight-paint viewport in background mode, see BLENDER_NOTES): weights go into a float
colour attribute (POINT domain), three bones per render in R, G, B, with flat light, colour type
VERTEX and the Raw view transform; the 16-bit render is split into 16-bit grayscale PNGs (65535 =
full weight). Meshes that are not skinned render black so they still occlude.
Precondition: the scene is configured (camera, resolution) by `render.apply_settings`. This pass
changes shading settings: never save the file afterwards.
"""

from __future__ import annotations

import re
from pathlib import Path

import bpy
import numpy as np

from .render import render_raw16
from .rigdata import MeshWeights

ATTR = "rigfit_impact"


def impact_filename(bone: str, taken: set[str]) -> str:
    """A file-name-safe, unique `impact/<name>.png` path for a bone."""
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", bone).strip(".") or "bone"
    name, i = stem, 1
    while name.lower() in taken:
        i += 1
        name = f"{stem}_{i}"
    taken.add(name.lower())
    return f"impact/{name}.png"


def _prepare(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    sh = scene.display.shading
    sh.light = "FLAT"
    sh.color_type = "VERTEX"
    sh.show_cavity = False
    sh.show_specular_highlight = False
    scene.view_settings.view_transform = "Raw"
    scene.world.color = (0.0, 0.0, 0.0)
    objs = [o for o in scene.objects if o.type == "MESH" and not o.hide_render]
    for o in objs:
        attrs = o.data.color_attributes
        attr = attrs.get(ATTR) or attrs.new(ATTR, "FLOAT_COLOR", "POINT")
        attrs.active_color = attr
        attrs.render_color_index = attrs.active_color_index
        zeros = np.zeros(len(o.data.vertices) * 4, np.float32)
        zeros[3::4] = 1.0
        attr.data.foreach_set("color", zeros)
    return objs


def render_impact_maps(scene: bpy.types.Scene, weights: list[MeshWeights], bones: list[str],
                       out_dir: Path, files: dict[str, str]) -> None:
    """Write `out_dir/files[bone]` for every bone: (H, W) uint16 grayscale PNG."""
    import cv2

    _prepare(scene)
    (out_dir / "impact").mkdir(parents=True, exist_ok=True)
    for start in range(0, len(bones), 3):
        group = bones[start:start + 3]
        for mw in weights:
            data = bpy.data.objects[mw.mesh].data
            rgba = np.zeros((mw.weights.shape[0], 4), np.float32)
            rgba[:, 3] = 1.0
            for ch, bone in enumerate(group):
                rgba[:, ch] = mw.column(bone)
            data.color_attributes[ATTR].data.foreach_set("color", rgba.ravel())
            data.update()
        img = render_raw16(scene)  # (H, W, 3) uint16
        for ch, bone in enumerate(group):
            cv2.imwrite(str(out_dir / files[bone]), np.ascontiguousarray(img[:, :, ch]))
