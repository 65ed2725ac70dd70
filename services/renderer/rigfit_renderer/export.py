"""Animation export: a registration folder + an animation document -> .fbx, .bvh, .glb/.gltf or .blend.

`export_animation(reg_folder, animation, out_path)` opens the registration's `scene.blend` with scripts off
(BlenderEngine.load), keys ONE action "rigfit" (a slot for the armature, one per mesh Key with shape keys)
and writes the format of the extension. `.json` is not exported here: the caller saves the document itself
(Animation.save). Command line, for processes that cannot import bpy (the trainer):

    python -m rigfit_renderer.export REG_DIR ANIM.json OUT.(fbx|bvh|glb|gltf|blend) [--debug]

-> exit 0 and one JSON line (ExportResult) on stdout, or exit 1 and one line `rigfit: error: ...` on stderr.

Keying: frame n of the document is keyed at its scene frame (`Animation.frame_numbers()`: start_frame + n);
the scene range is first..last, the scene rate the document's fps (fractional via fps_base). Every bone
named by any frame gets location, rotation_quaternion and scale keys at every frame, a bone or channel a
frame leaves out being keyed at its neutral value (scene.blend); quaternions are normalised and sign-aligned
with the previous key (same rotation, short-path interpolation). Every "Mesh/Key" named by any frame is
keyed likewise (clamped to its slider range like the renderer). Keys are LINEAR (frame gaps interpolate).
Unknown bones or shape keys, another armature or rig_sha256, frames before 0: ExportError.

Formats (settings for an exact round trip; tests/renderer/test_export.py measures them):
- .fbx: armature + skinned meshes, baked (all bones, every frame, no simplification), no leaf bones, bone
  axes Y/X, -Z forward / Y up, textures embedded. Blender's importer needs anim_offset=0, and it connects a
  bone whose head lies on its parent's tail, which then ignores its (exported) location keys, and reads key
  times with the integer scene rate (a 29.97 fps file comes in 1.001 times slower).
- .glb / .gltf (+ .bin and images beside it): armature + skinned meshes, every bone sampled at every frame,
  morph weights for shape keys, +Y up, times = frame / fps (glTF has no frame rate).
- .bvh: the armature only; no shape keys and no scale (dropped, with a warning). BVH is armature space:
  the armature object's rotation/translation are moved into the rest bones and a uniform object scale
  becomes the BVH global scale (a non-uniform one is refused). The file is Z-up (import it with
  axis_forward='Y', axis_up='Z').
- .blend: scene.blend with the action assigned, uncompressed.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import bpy
import mathutils

from rigfit_proto.animation import Animation

from .engine import BlenderEngine
from .errors import RigfitRendererError

FORMATS = (".fbx", ".bvh", ".glb", ".gltf", ".blend")
ACTION_NAME = "rigfit"


class ExportError(RigfitRendererError):
    """The animation cannot be exported as asked; str() says what to fix."""


@dataclass
class ExportResult:
    path: str
    format: str                  # "fbx", "bvh", "glb", "gltf", "blend"
    frames: int                  # keyed frames
    frame_range: tuple[int, int]
    bones: list[str]             # keyed bones
    shape_keys: list[str]        # keyed "Mesh/Key"
    seconds: float               # keying + writing (opening scene.blend excluded)
    files: list[str] = field(default_factory=list)     # all files written, `path` first
    warnings: list[str] = field(default_factory=list)  # what the format could not carry


def check_format(out_path: str | Path) -> str:
    """The lower-case extension of `out_path` if this module writes it, else ExportError."""
    name, ext = Path(out_path).name, Path(out_path).suffix.lower()
    if ext == ".json":
        raise ExportError(f"{name}: JSON is the animation document itself; save it (Animation.save), "
                          "it is not exported through Blender")
    if ext not in FORMATS:
        raise ExportError(f"{name}: cannot export {ext or 'a file without extension'}; "
                          f"write one of {', '.join(FORMATS)} (or .json)")
    return ext


def export_animation(reg_folder: str | Path, animation: Animation, out_path: str | Path) -> ExportResult:
    """Key `animation` on the registered rig and write `out_path`; replaces the current bpy session.

    Raises ExportError, or RenderError from BlenderEngine.load (no registration folder, unreadable scene).
    """
    out_path = Path(out_path)
    ext = check_format(out_path)
    if not animation.frames:
        raise ExportError("the animation has no frames: nothing to export")
    frames = animation.frame_numbers()
    if frames[0] < 0:
        raise ExportError(f"the animation starts at frame {frames[0]}: Blender scenes start at frame 0 or later")
    reg = BlenderEngine().load(reg_folder)
    if animation.armature != reg.rig.armature:
        raise ExportError(f"the animation is for armature {animation.armature!r}, the registration's is "
                          f"{reg.rig.armature!r}")
    if animation.rig_sha256 != reg.rig.sha256:
        raise ExportError(f"the animation was fitted on another rig file (rig_sha256 {animation.rig_sha256[:12]}, "
                          f"registration {reg.rig.sha256[:12]}): export it with that rig's registration")
    arm = bpy.data.objects[reg.rig.armature]
    keys = _shape_keys(reg, animation)
    t0 = time.perf_counter()
    scene = bpy.context.scene
    whole = max(1, round(animation.fps))
    scene.render.fps, scene.render.fps_base = whole, whole / animation.fps
    scene.frame_start, scene.frame_end = frames[0], frames[-1]
    _key_bones(arm, animation, frames)
    for key, kb in keys.items():
        neutral, owner = kb.value, kb.id_data   # id_data: the mesh's Key data-block
        values = [[min(max(f.shape_keys.get(key, neutral), kb.slider_min), kb.slider_max)] for f in animation.frames]
        _curves(_action_for(owner), owner, f'key_blocks["{_escape(kb.name)}"].value', values, frames, "Shape Keys")
    scene.frame_set(frames[0])
    out_path.parent.mkdir(parents=True, exist_ok=True)
    before = _stamps(out_path.parent)
    warnings = _WRITERS[ext](arm, animation, out_path, frames)
    if not out_path.is_file():
        raise ExportError(f"the {ext} exporter wrote no file {out_path}")
    written = sorted(p for p, t in _stamps(out_path.parent).items() if before.get(p) != t and p != str(out_path))
    return ExportResult(str(out_path), ext.lstrip("."), len(frames), (frames[0], frames[-1]), animation.bone_names(),
                        list(keys), time.perf_counter() - t0, [str(out_path), *written], warnings)


def _stamps(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size) for p in folder.iterdir() if p.is_file()}


# -- keying -----------------------------------------------------------------------------------------
def _escape(name: str) -> str:
    return name.replace("\\", "\\\\").replace('"', '\\"')


def _action_for(idb):
    """The shared "rigfit" action, assigned to `idb` (Blender adds a slot for it when keyed)."""
    action = bpy.data.actions.get(ACTION_NAME) or bpy.data.actions.new(ACTION_NAME)
    idb.animation_data_create().action = action
    return action


def _curves(action, owner, data_path: str, rows: list, frames: list[int], group: str) -> None:
    """One LINEAR F-curve per column of `rows` (one row per frame) in `owner`'s slot of `action`."""
    for i in range(len(rows[0])):
        fc = action.fcurve_ensure_for_datablock(owner, data_path, index=i, group_name=group)
        fc.keyframe_points.add(len(frames))
        fc.keyframe_points.foreach_set("co", [c for f, row in zip(frames, rows) for c in (float(f), row[i])])
        fc.keyframe_points.foreach_set("interpolation", [1] * len(frames))  # 1 = 'LINEAR'
        fc.update()


def _key_bones(arm, animation: Animation, frames: list[int]) -> None:
    names = animation.bone_names()
    missing = [b for b in names if b not in arm.pose.bones]
    if missing:
        raise ExportError(f"the animation names bone {missing[0]!r}, which armature {arm.name!r} does not have"
                          + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    if not names:
        return
    action = _action_for(arm)
    for name in names:
        pb = arm.pose.bones[name]
        pb.rotation_mode = "QUATERNION"
        n_loc, n_rot, n_scl = tuple(pb.location), tuple(pb.rotation_quaternion), tuple(pb.scale)
        locs, rots, scls, prev = [], [], [], None
        for f in animation.frames:
            ch = f.bones.get(name)
            locs.append(ch.location if ch and ch.location is not None else n_loc)
            scls.append(ch.scale if ch and ch.scale is not None else n_scl)
            q = mathutils.Quaternion(ch.rotation_quaternion if ch and ch.rotation_quaternion is not None else n_rot)
            q.normalize()
            if prev is not None and q.dot(prev) < 0:
                q.negate()
            rots.append(tuple(q))
            prev = q
        path = f'pose.bones["{_escape(name)}"]'
        for channel, rows in (("location", locs), ("rotation_quaternion", rots), ("scale", scls)):
            _curves(action, arm, f"{path}.{channel}", rows, frames, name)


def _shape_keys(reg, animation: Animation) -> dict:
    """"Mesh/Key" -> bpy ShapeKey for every key the animation names; registered keys only."""
    registered = {f"{s.mesh}/{s.name}": s for s in reg.shape_keys}
    out = {}
    for key in animation.shape_key_names():
        s = registered.get(key)
        obj = bpy.data.objects.get(s.mesh) if s else None
        kb = obj.data.shape_keys.key_blocks.get(s.name) if obj is not None and obj.data.shape_keys else None
        if kb is None:
            raise ExportError(f"the animation names shape key {key!r}, which is not registered (write MESH/KEY, "
                              f"one of: {', '.join(sorted(registered)[:8]) or 'none'})")
        out[key] = kb
    return out


# -- writers ----------------------------------------------------------------------------------------
def _select(arm, with_meshes: bool) -> None:
    """Select the armature (active) and, if asked, the meshes it deforms; nothing else."""
    chosen = [arm] + [o for o in bpy.context.view_layer.objects if with_meshes and o.type == "MESH"
                      and any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers)]
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in chosen:
        o.hide_set(False)
        o.hide_viewport = False
        o.select_set(True)
    bpy.context.view_layer.objects.active = arm


def _run(op, what: str, **kw) -> None:
    try:
        result = op(**kw)
    except RuntimeError as e:
        raise ExportError(f"the {what} exporter failed: {(str(e).strip().splitlines() or ['?'])[-1][:200]}") from None
    if "FINISHED" not in result:
        raise ExportError(f"the {what} exporter did not finish ({', '.join(result)})")


def _write_fbx(arm, animation, out: Path, frames) -> list[str]:
    _select(arm, with_meshes=True)
    _run(bpy.ops.export_scene.fbx, "FBX", filepath=str(out), use_selection=True, object_types={"ARMATURE", "MESH"},
         add_leaf_bones=False, primary_bone_axis="Y", secondary_bone_axis="X", use_armature_deform_only=False,
         armature_nodetype="NULL", axis_forward="-Z", axis_up="Y", global_scale=1.0, apply_unit_scale=True,
         apply_scale_options="FBX_SCALE_NONE", bake_anim=True, bake_anim_use_all_bones=True,
         bake_anim_use_nla_strips=False, bake_anim_use_all_actions=False, bake_anim_force_startend_keying=True,
         bake_anim_step=1.0, bake_anim_simplify_factor=0.0, path_mode="COPY", embed_textures=True)
    return []


def _write_gltf(arm, animation, out: Path, frames) -> list[str]:
    _select(arm, with_meshes=True)
    _run(bpy.ops.export_scene.gltf, "glTF", filepath=str(out),
         export_format="GLB" if out.suffix.lower() == ".glb" else "GLTF_SEPARATE", use_selection=True,
         export_yup=True, export_apply=False, export_cameras=False, export_lights=False, export_skins=True,
         export_def_bones=False, export_leaf_bone=False, export_rest_position_armature=True,
         export_animations=True, export_animation_mode="ACTIONS", export_frame_range=True, export_frame_step=1,
         export_force_sampling=True, export_optimize_animation_size=False, export_anim_slide_to_zero=False,
         export_bake_animation=False, export_anim_single_armature=True, export_morph=True,
         export_morph_animation=True, export_current_frame=False)
    return []


def _write_bvh(arm, animation, out: Path, frames) -> list[str]:
    warnings = []
    if animation.shape_key_names():
        warnings.append("BVH has no shape keys: the shape-key keys are not in the file")
    scaled = sorted({b for f in animation.frames for b, ch in f.bones.items()
                     if ch.scale is not None and max(abs(v - 1) for v in ch.scale) > 1e-6})
    if scaled:
        warnings.append(f"BVH has no scale channels: the scale of {', '.join(scaled[:5])} is not in the file")
    scale = _object_transform_into_rest(arm)
    _select(arm, with_meshes=False)
    _run(bpy.ops.export_anim.bvh, "BVH", filepath=str(out), frame_start=frames[0], frame_end=frames[-1],
         global_scale=scale, rotate_mode="NATIVE", root_transform_only=False)
    return warnings


def _object_transform_into_rest(arm) -> float:
    """Move the armature object's rotation/translation into its rest bones; return its uniform scale.

    Pose channels are bone-local, so a rigid change of the rest keeps every posed world matrix.
    """
    loc, rot, scl = arm.matrix_world.decompose()
    s = sum(scl) / 3
    if max(abs(v - s) for v in scl) > 1e-6 * abs(s):
        raise ExportError(f"armature {arm.name!r} has a non-uniform object scale {tuple(round(v, 6) for v in scl)}: "
                          "BVH cannot carry it; apply the scale in the rig and register it again")
    if loc.length == 0 and rot.angle == 0:
        return s
    # world = T(loc) R S(s) = S(s) T(loc / s) R for a uniform s: bake T(loc / s) R into the rest, keep S(s)
    arm.parent = None
    arm.matrix_world = mathutils.Matrix.LocRotScale(loc / s, rot, None)
    _select(arm, with_meshes=False)
    bpy.ops.object.transform_apply(location=True, rotation=True, scale=False)
    arm.scale = (s, s, s)
    return s


def _write_blend(arm, animation, out: Path, frames) -> list[str]:
    try:
        bpy.ops.wm.save_as_mainfile(filepath=str(out), compress=False, copy=True, relative_remap=True)
    except RuntimeError as e:
        raise ExportError(f"cannot save {out}: {(str(e).strip().splitlines() or ['?'])[-1][:200]}") from None
    return []


_WRITERS = {".fbx": _write_fbx, ".glb": _write_gltf, ".gltf": _write_gltf, ".bvh": _write_bvh, ".blend": _write_blend}


# -- command line -----------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 1, like every other refusal
        print(f"rigfit: error: {message} (usage: python -m rigfit_renderer.export REG_DIR ANIM.json OUT.ext)",
              file=sys.stderr)
        sys.exit(1)


def main(argv: list[str] | None = None) -> int:
    """`python -m rigfit_renderer.export REG_DIR ANIM.json OUT.ext`: 0 and a JSON line, or 1 and one error line."""
    ap = _Parser(prog="python -m rigfit_renderer.export", description=__doc__.split("\n")[0])
    ap.add_argument("reg_dir")
    ap.add_argument("animation")
    ap.add_argument("out")
    ap.add_argument("--debug", action="store_true", help="tracebacks and Blender's own output")
    a = ap.parse_args(argv)
    try:
        from pydantic import ValidationError

        from rigfit_proto.pose import validation_summary

        from .commands import blender_output

        check_format(a.out)
        try:
            anim = Animation.load(a.animation)
        except OSError as e:
            raise ExportError(f"cannot read {a.animation}: {e.strerror or e}") from None
        except ValidationError as e:
            raise ExportError(f"{a.animation} is not a valid animation: {validation_summary(e)}") from None
        with blender_output(a.debug):
            result = export_animation(a.reg_dir, anim, a.out)
    except Exception as e:  # noqa: BLE001 - one line for the caller, the traceback with --debug
        if a.debug:
            raise
        print(f"rigfit: error: {(str(e).strip().splitlines() or [type(e).__name__])[0]}", file=sys.stderr)
        return 1
    print(json.dumps(asdict(result)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
