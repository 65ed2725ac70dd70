"""Impact maps: each control's own normalised vertex weights seen from the registration camera,
and influence maps: how far each vertex moves when the control is probed (normalised to 1).

Method (no weight-paint viewport in background mode, see docs/blender_notes.md): weights go into a float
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


def freeze(scene: bpy.types.Scene) -> None:
    """Bake every rendered mesh at the pose it shows now (its evaluated copy as plain data, at its world
    matrix, no modifiers, no parent) and hide armatures from the render, so that a render no longer evaluates
    the rig: what a control rig's maps cost drops (docs/control_rigs.md). A pixel may differ from the live
    rig's, so plain rigs render live. A
    mesh whose modifiers change its vertex count, or that the viewport does not evaluate (hidden there), stays
    as it is (the maps are per vertex of the original), and then the armatures stay rendered."""
    dg = bpy.context.evaluated_depsgraph_get()
    kept = False
    for o in [o for o in scene.objects if o.type == "MESH" and not o.hide_render]:
        ev = o.evaluated_get(dg)
        if o.hide_viewport or not o.visible_get() or len(ev.data.vertices) != len(o.data.vertices):
            kept = True
            continue
        mesh = bpy.data.meshes.new_from_object(ev, preserve_all_data_layers=True, depsgraph=dg)
        world = ev.matrix_world.copy()
        o.modifiers.clear()
        o.parent = None
        o.data = mesh
        o.matrix_world = world
    for o in scene.objects if not kept else ():  # a mesh left as it is may still need its rig
        if o.type == "ARMATURE":
            o.hide_render = True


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


def render_vertex_maps(scene: bpy.types.Scene, meshes: list[tuple[str, int]], maps: list[tuple[str, np.ndarray]],
                       out_dir: Path, bake: bool = False) -> None:
    """Write each `out_dir/path` as a (H, W) uint16 grayscale PNG of per-vertex values in [0, 1].

    meshes: (mesh object name, vertex count) in the order the (N,) value arrays concatenate them. `bake`:
    `freeze` the scene first.
    """
    import cv2

    if bake:
        freeze(scene)
    _prepare(scene)
    for sub in {Path(p).parent for p, _ in maps}:
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    offsets = np.cumsum([0] + [n for _, n in meshes])
    for start in range(0, len(maps), 3):
        group = maps[start:start + 3]
        for (mesh, n), lo in zip(meshes, offsets):
            rgba = np.zeros((n, 4), np.float32)
            rgba[:, 3] = 1.0
            for ch, (_, values) in enumerate(group):
                rgba[:, ch] = np.clip(values[lo:lo + n], 0.0, 1.0)
            data = bpy.data.objects[mesh].data
            if ATTR not in data.color_attributes:  # a skinned mesh that does not render (_prepare)
                continue
            data.color_attributes[ATTR].data.foreach_set("color", rgba.ravel())
            data.update()
        img = render_raw16(scene)  # (H, W, 3) uint16
        for ch, (path, _) in enumerate(group):
            cv2.imwrite(str(out_dir / path), np.ascontiguousarray(img[:, :, ch]))
