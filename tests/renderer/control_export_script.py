"""Helper for test_control_export_blender.py (runs in its own process): export an animation of a control rig's
registered controls and re-import it onto the ORIGINAL rig file, printing RESULT {json} with, per format, the
largest vertex error (metres) of the evaluated face meshes against the original rig posed directly.

The animation: FRAMES seeded random poses inside the controls' search spaces (rig_model_export.random_poses).
Re-import onto the original rig (its own file opened fresh):
  blend: the action "rigfit" appended from the exported .blend and assigned to the armature (its slot);
  fbx / glb: the file imported beside the rig; of the imported armature's action only the F-curves of the
    registered controls are kept (what an animator edits; the file also bakes every other bone, deform and
    mechanism bones included, whose visual motion the rig's constraints make again) and assigned to the rig.
  fbx_all / glb_all (with --all): the imported action as it is (every baked bone) assigned to the rig.

Usage: python control_export_script.py REG_DIR RIG.blend WORK_DIR [--all]
"""

import json
import sys
from pathlib import Path

import bpy
import numpy as np

from rigfit_proto.animation import Animation
from rigfit_proto.registration import Registration
from rigfit_renderer.export import export_animation
from rigfit_renderer.rig_model_export import random_poses
from rigfit_renderer.rigdata import evaluated_positions

FRAMES = 3
SEED = 11


def animation(reg: Registration) -> Animation:
    frames = []
    for bones, _ in random_poses(reg, FRAMES, SEED)[1:]:
        frames.append({"bones": {n: {"location": list(loc), "rotation_quaternion": list(q)}
                                 for n, (loc, q) in bones.items()}})
    return Animation(rig_sha256=reg.rig.sha256, armature=reg.rig.armature, fps=24, start_frame=1, frames=frames)


def open_rig(rig: str):
    bpy.ops.wm.open_mainfile(filepath=rig, load_ui=False, use_scripts=False)


def reference(reg: Registration, anim: Animation, rig: str) -> list[np.ndarray]:
    open_rig(rig)
    pb = bpy.data.objects[reg.rig.armature].pose.bones
    out = []
    for f in anim.frames:
        for name, ch in f.bones.items():
            pb[name].rotation_mode = "QUATERNION"
            pb[name].location, pb[name].rotation_quaternion = ch.location, ch.rotation_quaternion
        out.append(evaluated_positions(list(reg.skinned_meshes)))
    return out


def assign(arm, action) -> None:
    ad = arm.animation_data or arm.animation_data_create()
    ad.action = action
    slots = [s for s in action.slots if s.target_id_type == "OBJECT"]
    if slots and ad.action_slot is None:
        ad.action_slot = slots[0]


def played(reg: Registration, anim: Animation) -> list[np.ndarray]:
    out = []
    for k in anim.frame_numbers():
        bpy.context.scene.frame_set(k)
        out.append(evaluated_positions(list(reg.skinned_meshes)))
    return out


def controls_only(action, controls: set[str]):
    """A copy of `action` with only the F-curves of `controls` (pose.bones["NAME"].*)."""
    keep = bpy.data.actions.new("controls")
    arm = bpy.data.objects[ARM]
    (arm.animation_data or arm.animation_data_create()).action = keep
    for layer in action.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                for fc in bag.fcurves:
                    name = fc.data_path.partition('pose.bones["')[2].partition('"]')[0]
                    if name not in controls:
                        continue
                    dst = keep.fcurve_ensure_for_datablock(arm, fc.data_path, index=fc.array_index)
                    for kp in fc.keyframe_points:
                        dst.keyframe_points.insert(kp.co[0], kp.co[1], options={"FAST"})
    return keep


def imported(reg: Registration, anim: Animation, rig: str, path: Path, only_controls: bool) -> list[np.ndarray]:
    open_rig(rig)
    before = set(bpy.data.objects)
    if path.suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path), anim_offset=0)
    else:
        bpy.context.scene.render.fps = int(anim.fps)
        bpy.ops.import_scene.gltf(filepath=str(path))
    new_arm = next(o for o in set(bpy.data.objects) - before if o.type == "ARMATURE")
    action = new_arm.animation_data.action
    arm = bpy.data.objects[reg.rig.armature]
    if only_controls:
        action = controls_only(action, {c.name for c in reg.facial_controls})
    assign(arm, action)
    for o in set(bpy.data.objects) - before:  # the imported copy must not stand in for the rig's meshes
        o.hide_viewport = True
    return played(reg, anim)


def main(reg_dir: str, rig: str, work: str) -> None:
    global ARM
    reg = Registration.load(reg_dir)
    ARM = reg.rig.armature
    anim = animation(reg)
    work_dir = Path(work)
    files = {}
    for ext in (".blend", ".fbx", ".glb"):
        files[ext] = work_dir / f"anim{ext}"
        export_animation(reg_dir, anim, files[ext])
    ref = reference(reg, anim, rig)
    motion = max(float(np.linalg.norm(r - ref[0], axis=1).max()) for r in ref)
    got = {}
    open_rig(rig)
    with bpy.data.libraries.load(str(files[".blend"]), link=False) as (src, dst):
        dst.actions = ["rigfit"]
    assign(bpy.data.objects[ARM], dst.actions[0])
    got["blend"] = played(reg, anim)
    for ext, name in ((".fbx", "fbx"), (".glb", "glb")):
        for only in (True, False) if ALL else (True,):
            try:
                got[name if only else name + "_all"] = imported(reg, anim, rig, files[ext], only)
            except Exception as e:  # noqa: BLE001 - measured, reported
                got[name if only else name + "_all"] = f"{type(e).__name__}: {e}"[:200]
    err = {k: (v if isinstance(v, str) else max(float(np.linalg.norm(a - b, axis=1).max()) for a, b in zip(v, ref)))
           for k, v in got.items()}
    print("RESULT " + json.dumps({"errors": err, "motion": motion, "frames": len(anim.frames),
                                  "face_height": reg.model_extra["face_height"]}))


ARM, ALL = "", False
if __name__ == "__main__":
    ALL = "--all" in sys.argv[4:]
    main(*sys.argv[1:4])
