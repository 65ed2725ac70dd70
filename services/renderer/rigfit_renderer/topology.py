"""Modifiers that change a skinned mesh's vertex count.

rigfit works on the vertices the Armature modifier deforms (weights, probes, the rig model, the metric), and
renders what it works on. `keep_vertex_count(meshes)` runs on the imported scene: a modifier after the
Armature modifier that changes the count (Subdivision Surface, most often, also where only its render levels
do; Edge Split, Solidify, ...) is turned off in the viewport and the render, with a warning naming it; one
before it (a Mirror not applied yet) is applied, in stack order, as Blender's "Apply" does, where the mesh
allows it (no shape keys, one user), else it is a RigImportError that says to apply it in Blender (also
when no modifier explains the count). Exported scenes carry the change; the bone animation rigfit writes
does not depend on it, and the modifiers still apply in the studio's own scene.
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
        arm_at = next((i for i, md in enumerate(obj.modifiers) if md.type == "ARMATURE"), len(obj.modifiers))
        for md in list(obj.modifiers)[arm_at + 1:]:  # before any evaluation (a hostile level 6), render levels too
            if md.type in ("SUBSURF", "MULTIRES") and (md.show_viewport or md.show_render) and \
                    max(md.levels, md.render_levels) > 0:
                md.show_viewport = md.show_render = False
                off.append(f"{_label(md)} on {name!r}")
        if _count(obj) == len(obj.data.vertices):
            continue
        for md in reversed(list(obj.modifiers)[arm_at + 1:]):  # after the Armature modifier: turned off
            n = _count(obj)
            if n == len(obj.data.vertices):
                break
            if md.show_viewport and _changes_count(obj, md, n):
                md.show_viewport = md.show_render = False
                off.append(f"{_label(md)} on {name!r}")
        for md in list(obj.modifiers)[:arm_at]:  # before it: applied in stack order, as Blender's Apply
            n = _count(obj)
            if n == len(obj.data.vertices):
                break
            if not md.show_viewport or not _changes_count(obj, md, n):
                continue
            label = f"{_label(md)} on {name!r}"  # read before Apply removes the modifier
            (applied if _apply(obj, md) else stuck).append(label)
            if label in stuck:
                break
        if not stuck and _count(obj) != len(obj.data.vertices):
            stuck.append(f"the modifiers of {name!r}")
    if stuck:
        raise RigImportError(f"modifiers before the Armature modifier change the vertex count and cannot be applied "
                             f"here (shape keys or shared mesh data): {', '.join(stuck[:4])}: apply them in Blender")
    warnings = []
    if off:
        warnings.append(f"modifiers that change the vertex count are off for registration, fitting and exported "
                        f"scenes: {', '.join(off[:4])}{' and more' if len(off) > 4 else ''} (the bone animation "
                        "is unaffected)")
    if applied:
        warnings.append(f"modifiers before the Armature modifier applied: {', '.join(applied[:4])}"
                        f"{' and more' if len(applied) > 4 else ''}")
    return warnings
