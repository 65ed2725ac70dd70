"""Key a `rigfit.animation/1` document (docs/contract.md) onto an armature as a NEW action.

`key_animation(arm, doc, scene, name)` -> the new action. Frame `f` of the document lands on scene frame
`scene.frame_current + (f - start_frame) * scene_fps / doc_fps` (the same frame numbers when the rates
match). Every bone a frame names gets location and rotation_quaternion keys (rotation mode set to
QUATERNION, quaternions sign-aligned), a channel a frame leaves out keyed at the bone's current value;
every "Mesh/Key" gets value keys on that mesh's Key (clamped to the slider). Keys are LINEAR. The armature's
previous action is kept (a fake user, so saving the file keeps it) and only unassigned. Unknown bones or
shape keys: KeyingError naming them.
"""

from __future__ import annotations

import bpy
import mathutils


class KeyingError(ValueError):
    """The document does not fit this armature; str() is one line."""


def frame_map(doc: dict, scene) -> list[float]:
    """Scene frame of every document frame, in order."""
    start = int(doc.get("start_frame") or 0)
    fps_doc = float(doc.get("fps") or 24.0)
    fps_scene = scene.render.fps / scene.render.fps_base
    base = scene.frame_current
    out = []
    for i, f in enumerate(doc["frames"]):
        n = int(f.get("frame", start + i))
        out.append(base + (n - start) * fps_scene / fps_doc)
    return out


def key_animation(arm, doc: dict, scene, name: str):
    frames = doc.get("frames") or []
    if not frames:
        raise KeyingError("the animation has no frames yet: nothing to import")
    times = frame_map(doc, scene)
    bones = sorted({b for f in frames for b in (f.get("bones") or {})})
    missing = [b for b in bones if b not in arm.pose.bones]
    if missing:
        raise KeyingError(f"armature {arm.name!r} has no bone {missing[0]!r}: is this the rig that was sent?")
    keys = _shape_keys(arm, {k for f in frames for k in (f.get("shape_keys") or {})})
    action = bpy.data.actions.new(name)
    _assign(arm, action)
    for bone in bones:
        pb = arm.pose.bones[bone]
        pb.rotation_mode = "QUATERNION"
        n_loc, n_rot = tuple(pb.location), tuple(pb.rotation_quaternion)
        locs, rots, prev = [], [], None
        for f in frames:
            ch = (f.get("bones") or {}).get(bone) or {}
            locs.append(tuple(ch.get("location") or n_loc))
            q = mathutils.Quaternion(ch.get("rotation_quaternion") or n_rot)
            q.normalize()
            if prev is not None and q.dot(prev) < 0:
                q.negate()
            rots.append(tuple(q))
            prev = q
        path = f'pose.bones["{_escape(bone)}"]'
        _curves(action, arm, f"{path}.location", locs, times, bone)
        _curves(action, arm, f"{path}.rotation_quaternion", rots, times, bone)
    per_key: dict = {}  # without layered actions (Blender 4.2-4.3): one action per shape-key datablock
    for key, kb in keys.items():
        owner, neutral = kb.id_data, kb.value
        values = [(min(max(float((f.get("shape_keys") or {}).get(key, neutral)), kb.slider_min), kb.slider_max),)
                  for f in frames]
        if hasattr(action, "fcurve_ensure_for_datablock"):
            target = action
        elif (target := per_key.get(owner.name)) is None:
            target = per_key[owner.name] = bpy.data.actions.new(f"{name} keys")
        _assign(owner, target)
        _curves(target, owner, f'key_blocks["{_escape(kb.name)}"].value', values, times, "Shape Keys")
    scene.frame_set(scene.frame_current)  # show the keyed pose
    return action


def _shape_keys(arm, names: set[str]) -> dict:
    out = {}
    for key in sorted(names):
        mesh, _, kname = key.partition("/")
        obj = bpy.data.objects.get(mesh)
        sk = obj.data.shape_keys if obj is not None and obj.type == "MESH" else None
        kb = sk.key_blocks.get(kname) if sk else None
        if kb is None:
            raise KeyingError(f"no shape key {key!r} (mesh/key) in this file: is this the rig that was sent?")
        out[key] = kb
    return out


def _assign(idb, action) -> None:
    ad = idb.animation_data_create()
    if ad.action is not None and ad.action != action:
        ad.action.use_fake_user = True
    ad.action = action


def _escape(name: str) -> str:
    return name.replace("\\", "\\\\").replace('"', '\\"')


def _curves(action, owner, data_path: str, rows: list, times: list[float], group: str) -> None:
    for i in range(len(rows[0])):
        if hasattr(action, "fcurve_ensure_for_datablock"):  # Blender 4.4+: layered, slotted actions
            fc = action.fcurve_ensure_for_datablock(owner, data_path, index=i, group_name=group)
        else:
            fc = action.fcurves.new(data_path, index=i, action_group=group)
        fc.keyframe_points.add(len(times))
        fc.keyframe_points.foreach_set("co", [c for t, row in zip(times, rows) for c in (float(t), row[i])])
        fc.keyframe_points.foreach_set("interpolation", [1] * len(times))  # 1 = 'LINEAR'
        fc.update()
