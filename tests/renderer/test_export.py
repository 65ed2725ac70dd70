"""Animation export round trips with real bpy (subprocesses): JSON -> .fbx/.glb/.gltf/.bvh/.blend -> re-import.

Rigs: "sample" (var/sample), "kaiju" (rigs/kaiju) and "moved": the sample rig with its armature OBJECT rotated
90 deg about Z, moved and scaled 1.5, three bones (neck, head, lip.B) posed away from rest in its neutral and
a shape key Skin/Puff whose neutral value is 0.25. Each gets a 5-frame animation (jaw/Chin rotations, a
location, a bone left out of one frame, a location-only frame; "moved" also a shape key, clamped once).

Reference: the registered scene posed frame by frame by BlenderEngine.apply (what the renderer shows). The
error of a bone = the largest displacement of its frame (origin and three axes drawn one face height long)
between the re-imported and the reference world matrix (armature matrix_world @ pose_bone.matrix), in face
heights (registration face_height); tolerance 1e-4, on the animated bones and on all bones. Also compared:
skinning matrices (world @ (matrix_world @ bone.matrix_local)^-1, what moves the vertices), which do not
depend on how an importer orients the rest bones. .blend: the channels themselves (1e-6: float32 storage).

What Blender 5.0's importers need:
- FBX: import_scene.fbx(anim_offset=0), or the keys land one frame later. Axes and units round-trip with the
  defaults on both sides (-Z forward, Y up, bone axes Y/X). The importer GUESSES use_connect (a child whose
  head lies on its parent's tail) and a connected bone ignores location: kaiju's Nose (on Head's tail,
  location keyed) lost 0.05 face heights until every bone is disconnected after import (the file holds the
  keys, as DCCs without "connected" bones read them). It converts key times with the INTEGER scene rate
  (io_scene_fbx import_fbx.py passes scene.render.fps, not fps / fps_base), so a 29.97 fps file (TimeMode
  NTSC, written correctly) comes in stretched by 30 / 29.97: frame k is read at k * 30 / 29.97.
- glTF: set the scene's fps to the animation's before import_scene.gltf() (glTF stores seconds). Bone and mesh
  data names are kept; object names may get a suffix (Skin -> Skin.001), so shape keys are matched by mesh
  data name; an "Icosphere" bone-shape object is added.
- BVH: import_anim.bvh(axis_forward='Y', axis_up='Z') (the file is Z-up), frame_start = the first frame (the
  importer clamps it to >= 1, so kaiju's frame 0 lands on 1). It builds a new armature (named after the
  file, same bone names) with its own rest orientation (roll 0, tails at children), so its world matrices
  differ from the rig's by a constant per-bone rotation: compared are bone heads and skinning matrices. BVH
  carries no scale and no shape keys.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

if __name__ == "__main__":  # run as a bpy helper script (bottom of this file): make conftest importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pytest

from conftest import run_python, subprocess_env

TOL = 1e-4
FORMATS = ("fbx", "glb", "gltf", "bvh", "blend")
TIMINGS = {"sample": (3, 30.0), "kaiju": (0, 24.0), "moved": (7, 29.97)}   # start_frame, fps
CONTROLS = {"sample": ("jaw", "lip_corner.L", "brow_inner.R"), "moved": ("jaw", "lip_corner.L", "brow_inner.R"),
            "kaiju": ("Chin", "Nose", "Chin_Tip")}   # rotated, + location, left out of frame 2


def _qmul(a, b):  # Hamilton product, w first
    (w1, x1, y1, z1), (w2, x2, y2, z2) = a, b
    return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]


def _qaxis(axis: int, deg: float):
    return [math.cos(math.radians(deg) / 2)] + [math.sin(math.radians(deg) / 2) * (i == axis) for i in range(3)]


def make_animation(rig: str, reg_dir: Path) -> dict:
    """The test take: absolute channels = registered neutral * deltas (docs/contract.md), as the trainer writes it."""
    reg = json.loads((reg_dir / "registration.json").read_text())
    neutral = {c["name"]: c["neutral"] for c in reg["facial_controls"]}
    (start, fps), h, frames = TIMINGS[rig], reg["face_height"], []
    for n in range(5):
        t, bones = n / 4, {}
        for i, b in enumerate(CONTROLS[rig]):
            delta = _qmul(_qaxis(0, (-25 if i == 1 else 25) * t), _qaxis(2, 10 * t))
            q = _qmul(neutral[b]["rotation_quaternion"], delta)
            ch = {"rotation_quaternion": q}
            if i == 1:
                ch["location"] = [x + d * h * t for x, d in zip(neutral[b]["location"], (0.05, -0.03, 0.02))]
                if n == 3:
                    del ch["rotation_quaternion"]   # location only: rotation stays neutral
            if not (i == 2 and n == 2):
                bones[b] = ch
        keys = {f"{s['mesh']}/{s['name']}": (1.3 if n == 4 else 0.8 * t) for s in reg["shape_keys"]} if n != 1 else {}
        frames.append({"frame": start + n, "source": f"f{n}.png", "loss": 0.01 * n, "confidence": None, "flags": [],
                       "bones": bones, "shape_keys": keys, "note": "kept"})
    return {"format": "rigfit.animation/1", "rig_sha256": reg["rig"]["sha256"], "armature": reg["rig"]["armature"],
            "fps": fps, "start_frame": start, "frames": frames, "method": "test"}


def export_cli(reg_dir, anim, out) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rigfit_renderer.export", str(reg_dir), str(anim), str(out)],
                          capture_output=True, text=True, timeout=300, env=subprocess_env())


# -- fixtures (once per module) ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def regs(registered, sample_rig_blend, tmp_path_factory) -> dict[str, Path]:
    out = {"sample": registered("sample"), "kaiju": registered("kaiju")}
    folder = tmp_path_factory.mktemp("moved")
    run_python([__file__, "moved", sample_rig_blend, folder / "moved.blend"], timeout=300)
    proc = subprocess.run([str(Path(sys.executable).parent / "rigfit"), "register", str(folder / "moved.blend"),
                           "--out", str(folder / "reg")], capture_output=True, text=True, timeout=300,
                          env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    out["moved"] = folder / "reg"
    return out


@pytest.fixture(scope="module")
def measured(regs, tmp_path_factory) -> dict:
    """rig -> {"exports": {fmt: CLI summary + wall_s}, "errors": {fmt: measured errors}}; printed as a table."""
    results = {}
    for rig, reg_dir in regs.items():
        folder = tmp_path_factory.mktemp(f"export-{rig}")
        anim = folder / "anim.json"
        anim.write_text(json.dumps(make_animation(rig, reg_dir)))
        exports = {}
        for fmt in FORMATS:
            t0 = time.perf_counter()
            proc = export_cli(reg_dir, anim, folder / f"anim.{fmt}")
            assert proc.returncode == 0 and not proc.stderr.strip(), f"{rig} {fmt}: {proc.stderr[-3000:]}"
            exports[fmt] = {**json.loads(proc.stdout.strip().splitlines()[-1]), "wall_s": time.perf_counter() - t0}
        run_python([__file__, "check", reg_dir, anim, folder, folder / "errors.json"], timeout=600)
        results[rig] = {"exports": exports, "errors": json.loads((folder / "errors.json").read_text())}
    for rig, r in results.items():
        for fmt in FORMATS:
            e, x = r["errors"][fmt], r["exports"][fmt]
            print(f"\n{rig:6} {fmt:5} export {x['seconds'] * 1000:6.0f} ms (process {x['wall_s']:.2f} s)  "
                  + "  ".join(f"{k} {v:.2e}" for k, v in e.items() if isinstance(v, float)))
    return results


# -- round trips ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("rig", ["sample", "kaiju", "moved"])
@pytest.mark.parametrize("fmt", ["fbx", "glb", "gltf", "bvh"])
def test_reimport_matches_the_rig(measured, rig, fmt):
    e = measured[rig]["errors"][fmt]
    assert not e["missing_bones"], e
    checked = ("heads", "heads_all", "skin", "skin_all") if fmt == "bvh" else ("world", "world_all", "skin", "skin_all")
    for key in checked:
        assert e[key] <= TOL, f"{rig} {fmt}: {key} error {e[key]:.3g} face heights > {TOL}"
    if fmt != "bvh" and e["shape_keys"] is not None:
        assert e["shape_keys"] <= 1e-4, e
    x = measured[rig]["exports"][fmt]
    assert x["frames"] == 5 and x["frame_range"] == [TIMINGS[rig][0], TIMINGS[rig][0] + 4]
    assert x["bones"] == list(CONTROLS[rig]) and Path(x["files"][0]).is_file()
    if fmt == "bvh" and rig == "moved":
        assert any("shape key" in w for w in x["warnings"]), x


@pytest.mark.parametrize("rig", ["sample", "kaiju", "moved"])
def test_blend_holds_the_channels(measured, rig):
    e = measured[rig]["errors"]["blend"]
    assert e["action"] == "rigfit" and e["frame_range"] == [TIMINGS[rig][0], TIMINGS[rig][0] + 4]
    assert e["fps"] == pytest.approx(TIMINGS[rig][1], rel=1e-9)
    assert e["channels"] <= 1e-6 and e["unkeyed_bones_exact"], e
    assert e["shape_keys"] is None or e["shape_keys"] <= 1e-6, e
    if rig == "moved":
        assert e["shape_key_values"][1] == pytest.approx(0.25) and e["shape_key_values"][4] == pytest.approx(1.0)


def test_gltf_writes_its_buffer_beside(measured):
    files = [Path(p).name for p in measured["sample"]["exports"]["gltf"]["files"]]
    assert files[0] == "anim.gltf" and "anim.bin" in files


def test_json_round_trip_is_exact(regs, tmp_path):
    from rigfit_proto.animation import Animation

    doc = make_animation("moved", regs["moved"])
    anim = Animation.model_validate(doc)
    anim.save(tmp_path / "a.json")
    again = json.loads((tmp_path / "a.json").read_text())
    assert again == doc   # extra fields kept, channels left out stay out
    assert Animation.load(tmp_path / "a.json") == anim and anim.frame_numbers() == [7, 8, 9, 10, 11]


def test_animation_model_refuses_bad_documents():
    from pydantic import ValidationError

    from rigfit_proto.animation import Animation

    base = {"rig_sha256": "x", "armature": "Armature"}
    for bad in ({"frames": [{"frame": 2}, {"frame": 2}]}, {"start_frame": 5, "frames": [{"frame": 4}]},
                {"fps": 0}, {"frames": [{"bones": {"jaw": {"rotation": [1, 0, 0, 0]}}}]},
                {"frames": [{"bones": {"jaw": {"rotation_quaternion": [0, 0, 0, 0]}}}]},
                {"format": "rigfit.animation/2"}):
        with pytest.raises(ValidationError):
            Animation.model_validate({**base, **bad})
    assert Animation.model_validate({**base, "frames": [{}, {"frame": 5}]}).frame_numbers() == [0, 5]


@pytest.mark.parametrize("case, needle", [("anim.obj", ".obj"), ("anim.json", "json"), ("unknown_bone", "Jawz"),
                                          ("other_rig", "rig_sha256"), ("not_a_reg", "registration"),
                                          ("broken_json", "not a valid animation")])
def test_cli_refuses_with_one_line(regs, tmp_path, case, needle):
    reg_dir = tmp_path if case == "not_a_reg" else regs["sample"]
    doc = make_animation("sample", regs["sample"])
    if case == "unknown_bone":
        doc["frames"][1]["bones"]["Jawz"] = {"location": [0, 0, 0]}
    if case == "other_rig":
        doc["rig_sha256"] = "0" * 64
    anim = tmp_path / "anim.json"
    anim.write_text("{not json" if case == "broken_json" else json.dumps(doc))
    out = tmp_path / "out" / (case if case.startswith("anim.") else "anim.fbx")
    proc = export_cli(reg_dir, anim, out)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1 and lines[0].startswith("rigfit: error: "), proc.stderr[-2000:]
    assert needle.lower() in lines[0].lower() and "Traceback" not in proc.stderr and not out.exists()


# -- bpy helpers, run as `python tests/renderer/test_export.py moved|check ...` ------------------------------------
def _make_moved(src: str, out: str) -> None:
    import bpy
    import mathutils

    bpy.ops.wm.open_mainfile(filepath=src, load_ui=False, use_scripts=False)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    arm.rotation_mode, arm.rotation_euler = "XYZ", (0.0, 0.0, math.radians(90))
    arm.location, arm.scale = (0.2, -0.1, 0.05), (1.5, 1.5, 1.5)
    for name, axis, deg, loc in (("head", "X", 8, (0, 0.002, 0)), ("lip.B", "X", 6, (0, 0, 0)),
                                 ("neck", "Z", 4, (0.001, 0, 0))):
        pb = arm.pose.bones[name]
        pb.rotation_mode = "QUATERNION"
        pb.rotation_quaternion = mathutils.Quaternion(mathutils.Vector((1, 0, 0) if axis == "X" else (0, 0, 1)),
                                                      math.radians(deg))
        pb.location = loc
    skin = bpy.data.objects["Skin"]
    skin.shape_key_add(name="Basis")
    kb = skin.shape_key_add(name="Puff")
    for v, p in zip(skin.data.vertices, kb.data):
        p.co = v.co + v.normal * 0.01
    kb.value = 0.25
    bpy.ops.wm.save_as_mainfile(filepath=out, compress=False)


def _frame_error(a, b, h: float) -> float:
    d = a - b
    t = d.col[3].xyz
    return max([t.length] + [(d.col[i].xyz * h + t).length for i in range(3)]) / h


def _matrices(arm) -> dict:
    """bone -> (world matrix, skinning matrix), both in world space."""
    mw = arm.matrix_world
    return {pb.name: ((mw @ pb.matrix).copy(), (mw @ pb.matrix @ pb.bone.matrix_local.inverted() @ mw.inverted()))
            for pb in arm.pose.bones}


def _key_values(keys: list[str], scene) -> dict:
    out = {}
    for key in keys:
        mesh, name = key.split("/", 1)
        for o in scene.objects:
            sk = o.data.shape_keys if o.type == "MESH" else None
            if sk and (o.name == mesh or o.data.name == mesh) and name in sk.key_blocks:
                out[key] = sk.key_blocks[name].value
    return out


def _check(reg_dir: str, anim_path: str, folder: str, out: str) -> None:
    import bpy

    from rigfit_proto.animation import Animation
    from rigfit_renderer.engine import BlenderEngine

    anim = Animation.load(anim_path)
    eng = BlenderEngine()
    reg = eng.load(reg_dir)
    h, frames, animated = reg.model_extra["face_height"], anim.frame_numbers(), set(anim.bone_names())
    keys = [f"{s.mesh}/{s.name}" for s in reg.shape_keys]
    arm = bpy.data.objects[reg.rig.armature]
    ref, ref_keys, ref_ch = [], [], []
    for f in anim.frames:
        eng.apply(f.pose())
        bpy.context.view_layer.update()
        ref.append(_matrices(arm))
        ref_keys.append(_key_values(keys, bpy.context.scene))
        ref_ch.append({pb.name: (*pb.location, *pb.rotation_quaternion, *pb.scale) for pb in arm.pose.bones})
    result = {}
    for fmt in ("fbx", "glb", "gltf", "bvh"):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        scene.render.fps, scene.render.fps_base = round(anim.fps), round(anim.fps) / anim.fps
        path, offset, stretch = str(Path(folder) / f"anim.{fmt}"), 0, 1.0
        if fmt == "fbx":
            bpy.ops.import_scene.fbx(filepath=path, anim_offset=0)
            stretch = round(anim.fps) / anim.fps   # the importer's time scale (see the module docstring)
        elif fmt == "bvh":
            offset = max(1, frames[0]) - frames[0]
            bpy.ops.import_anim.bvh(filepath=path, axis_forward="Y", axis_up="Z", frame_start=frames[0] + offset,
                                    rotate_mode="NATIVE", use_fps_scale=False)
        else:
            bpy.ops.import_scene.gltf(filepath=path)
        (imported,) = [o for o in scene.objects if o.type == "ARMATURE"]
        if fmt == "fbx":   # undo the importer's use_connect guess (see the module docstring)
            bpy.context.view_layer.objects.active = imported
            bpy.ops.object.mode_set(mode="EDIT")
            for eb in imported.data.edit_bones:
                eb.use_connect = False
            bpy.ops.object.mode_set(mode="OBJECT")
        e = dict.fromkeys(("world", "world_all", "skin", "skin_all", "heads", "heads_all"), 0.0)
        e["shape_keys"], e["missing_bones"] = (0.0 if keys and fmt != "bvh" else None), []
        for k, fr in enumerate(frames):
            at = (fr + offset) * stretch
            scene.frame_set(int(at), subframe=at - int(at))
            got = _matrices(imported)
            for name, (w, s) in ref[k].items():
                if name not in got:
                    e["missing_bones"].append(name)
                    continue
                gw, gs = got[name]
                for what, err in (("world", _frame_error(gw, w, h)), ("skin", _frame_error(gs, s, h)),
                                  ("heads", (gw.translation - w.translation).length / h)):
                    e[what + "_all"] = max(e[what + "_all"], err)
                    if name in animated:
                        e[what] = max(e[what], err)
            if e["shape_keys"] is not None:
                vals = _key_values(keys, scene)
                e["shape_keys"] = max([e["shape_keys"]] + [abs(vals.get(key, math.inf) - v)
                                                           for key, v in ref_keys[k].items()])
        result[fmt] = e
    bpy.ops.wm.open_mainfile(filepath=str(Path(folder) / "anim.blend"), load_ui=False, use_scripts=False)
    scene, arm = bpy.context.scene, bpy.data.objects[reg.rig.armature]
    e = {"action": arm.animation_data.action.name, "frame_range": [scene.frame_start, scene.frame_end],
         "fps": scene.render.fps / scene.render.fps_base, "channels": 0.0, "unkeyed_bones_exact": True,
         "shape_keys": 0.0 if keys else None, "shape_key_values": []}
    for k, fr in enumerate(frames):
        scene.frame_set(fr)
        for pb in arm.pose.bones:
            got = (*pb.location, *pb.rotation_quaternion, *pb.scale)
            if pb.name in animated:
                e["channels"] = max([e["channels"]] + [abs(a - b) for a, b in zip(got, ref_ch[k][pb.name])])
            elif got != ref_ch[k][pb.name]:
                e["unkeyed_bones_exact"] = False
        if keys:
            vals = _key_values(keys, scene)
            e["shape_keys"] = max([e["shape_keys"]] + [abs(vals[key] - v) for key, v in ref_keys[k].items()])
            e["shape_key_values"].append(vals[keys[0]])
    result["blend"] = e
    Path(out).write_text(json.dumps(result))


if __name__ == "__main__":
    command, *args = sys.argv[1:]
    {"moved": _make_moved, "check": _check}[command](*args)
