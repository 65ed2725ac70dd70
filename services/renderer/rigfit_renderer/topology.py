"""Modifiers that change a skinned mesh's vertex count.

rigfit works on the vertices the Armature modifier deforms (weights, probes, the rig model, the metric), and
renders what it works on. `keep_vertex_count(meshes)` runs on the imported scene: a modifier after the
Armature modifier that changes the count (Subdivision Surface, most often; Edge Split, Solidify, ...) is
turned off in the viewport and the render, with a warning naming it; one before it (a Mirror not applied yet)
is applied, as Blender's "Apply" does, where the mesh allows it (no shape keys, one user), else it is a
RigImportError that says to apply it in Blender. The animation rigfit writes moves bones: the modifiers
still apply in the studio's scene.
"""

from __future__ import annotations

import bpy

from .errors import RigImportError


def _count(obj) -> int:
    bpy.context.view_layer.update()
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    try:
        return len(me.vertices)
    finally:
        ev.to_mesh_clear()


def _label(md) -> str:
    return f"{md.type.replace('_', ' ').title()} {md.name!r}"


def _changes_count(obj, md, n: int) -> bool:
    """Whether turning `md` off changes the evaluated vertex count (now `n`); leaves it as it was."""
    md.show_viewport = False
    try:
        return _count(obj) != n
    finally:
        md.show_viewport = True


def _apply(obj, md) -> bool:
    if obj.data.shape_keys is not None or obj.data.users > 1:
        return False
    with bpy.context.temp_override(object=obj, active_object=obj):
        try:
            bpy.ops.object.modifier_apply(modifier=md.name)
        except RuntimeError:
            return False
    return True


def keep_vertex_count(meshes: list[str]) -> list[str]:
    """Make each mesh's evaluated vertex count its own (module docstring); returns the warnings."""
    off, applied, stuck = [], [], []
    for name in meshes:
        obj = bpy.data.objects[name]
        if _count(obj) == len(obj.data.vertices):
            continue
        arm_at = next((i for i, md in enumerate(obj.modifiers) if md.type == "ARMATURE"), len(obj.modifiers))
        for i, md in reversed(list(enumerate(obj.modifiers))):
            n = _count(obj)
            if n == len(obj.data.vertices):
                break
            if not md.show_viewport or md.type == "ARMATURE" or not _changes_count(obj, md, n):
                continue
            if i > arm_at:
                md.show_viewport = md.show_render = False
                off.append(f"{_label(md)} on {name!r}")
            elif _apply(obj, md):
                applied.append(f"{_label(md)} on {name!r}")
            else:
                stuck.append(f"{_label(md)} on {name!r}")
    if stuck:
        raise RigImportError(f"modifiers before the Armature modifier change the vertex count and cannot be applied "
                             f"here (shape keys or shared mesh data): {', '.join(stuck[:4])}: apply them in Blender")
    warnings = []
    if off:
        warnings.append(f"modifiers that change the vertex count are off for registration and fitting: "
                        f"{', '.join(off[:4])}{' and more' if len(off) > 4 else ''} (the animation is unaffected)")
    if applied:
        warnings.append(f"modifiers before the Armature modifier applied: {', '.join(applied[:4])}"
                        f"{' and more' if len(applied) > 4 else ''}")
    return warnings
