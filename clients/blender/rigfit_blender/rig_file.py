"""The rig as rigfit receives it: a .blend of the armature and the meshes it deforms, nothing else.

`write_rig(arm, folder)` -> (path, warnings). The file holds one scene ("rigfit") whose collection links
the armature and every mesh with an Armature modifier on it, written with bpy.data.libraries.write (their
materials, packed images and armature data come along); the user's own scenes and collections are not
written and are left as they were. An image used by those meshes that is neither packed nor generated
stays on this machine: a warning names it (pack it, File > External Data > Pack Resources, to send it).
"""

from __future__ import annotations

import os
import re

import bpy


def deformed_meshes(arm) -> list:
    return [o for o in bpy.data.objects if o.type == "MESH"
            and any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers)]


def write_rig(arm, folder: str) -> tuple[str, list[str]]:
    meshes = deformed_meshes(arm)
    warnings = [f"texture {os.path.basename(bpy.path.abspath(img.filepath)) or img.name} is not packed: "
                "it is not sent (pack it to send it)" for img in _external_images(meshes)]
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", arm.name).strip("._") or "rig"
    path = os.path.join(folder, f"{safe}.blend")
    scene = bpy.data.scenes.new("rigfit")
    coll = bpy.data.collections.new("rigfit rig")
    try:
        scene.collection.children.link(coll)
        for obj in [arm, *meshes]:
            coll.objects.link(obj)
        scene.render.fps, scene.render.fps_base = bpy.context.scene.render.fps, bpy.context.scene.render.fps_base
        bpy.data.libraries.write(path, {scene}, path_remap="NONE", fake_user=False, compress=False)
    finally:
        bpy.data.collections.remove(coll)
        bpy.data.scenes.remove(scene)
    return path, warnings


def _external_images(meshes) -> list:
    seen, out = set(), []
    for obj in meshes:
        for slot in obj.material_slots:
            mat = slot.material
            if mat is None or mat.node_tree is None:
                continue
            for node in mat.node_tree.nodes:
                img = getattr(node, "image", None)
                if img is None or img.name in seen:
                    continue
                seen.add(img.name)
                if img.packed_file is None and img.source == "FILE":
                    out.append(img)
    return out
