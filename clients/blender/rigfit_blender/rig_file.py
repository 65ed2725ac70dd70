"""The rig as rigfit receives it: the armature and the meshes it deforms, nothing else.

`write_rig(arm, folder)` -> (path, warnings). A .blend holding one scene ("rigfit") whose collection links
the armature and every mesh with an Armature modifier on it, written with bpy.data.libraries.write (their
materials, packed images and armature data come along); the user's own scenes and collections are not
written and are left as they were. When those meshes use image files that are not packed, the path is a
.zip of that .blend and a `textures/` folder with copies of the files (the written .blend names them
`//textures/...`; the user's images keep their paths). An image file that cannot be read is not sent: a
warning names it by file name.
"""

from __future__ import annotations

import os
import re
import shutil
import zipfile

import bpy


def deformed_meshes(arm) -> list:
    return [o for o in bpy.data.objects if o.type == "MESH"
            and any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers)]


def write_rig(arm, folder: str) -> tuple[str, list[str]]:
    meshes = deformed_meshes(arm)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", arm.name).strip("._") or "rig"
    rig_dir = os.path.join(folder, "rig")
    os.makedirs(rig_dir)
    path = os.path.join(rig_dir, f"{safe}.blend")
    copied, warnings = _copy_textures(_external_images(meshes), os.path.join(rig_dir, "textures"))
    scene = bpy.data.scenes.new("rigfit")
    coll = bpy.data.collections.new("rigfit rig")
    try:
        for img, rel, _ in copied:
            img.filepath_raw = rel  # not .filepath: that reloads the image (unsaved paint would be lost)
        scene.collection.children.link(coll)
        for obj in [arm, *meshes]:
            coll.objects.link(obj)
        scene.render.fps, scene.render.fps_base = bpy.context.scene.render.fps, bpy.context.scene.render.fps_base
        bpy.data.libraries.write(path, {scene}, path_remap="NONE", fake_user=False, compress=False)
    finally:
        for img, _, original in copied:
            img.filepath_raw = original
        bpy.data.collections.remove(coll)
        bpy.data.scenes.remove(scene)
    if not copied:
        return path, warnings
    out = os.path.join(folder, f"{safe}.zip")
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for root, _dirs, files in os.walk(rig_dir):
            for name in files:
                full = os.path.join(root, name)
                z.write(full, os.path.relpath(full, rig_dir))
    return out, warnings


def _copy_textures(images, textures: str) -> tuple[list, list[str]]:
    """Copy each image file into `textures`; [(image, "//textures/NAME", its own path)] and warnings."""
    copied, warnings, used = [], [], set()
    for img in images:
        src = bpy.path.abspath(img.filepath, library=img.library)
        base = re.sub(r"[^A-Za-z0-9_.-]+", "_", os.path.basename(src)) or "texture"
        name, n = base, 1
        while name.lower() in used:
            stem, ext = os.path.splitext(base)
            name, n = f"{stem}_{n}{ext}", n + 1
        try:
            os.makedirs(textures, exist_ok=True)
            shutil.copyfile(src, os.path.join(textures, name))
        except OSError:
            warnings.append(f"texture {os.path.basename(src) or img.name} cannot be read: it is not sent")
            continue
        used.add(name.lower())
        copied.append((img, f"//textures/{name}", img.filepath))
    return copied, warnings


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
