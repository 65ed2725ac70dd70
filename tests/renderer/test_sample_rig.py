"""Tests for rigfit_renderer.sample_rig.

bpy state is process-global, so the generator and every inspection run in subprocesses; the helpers
below add the source folders to PYTHONPATH (keeping whatever is there) so the tests also work before
the packages are installed.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib
import subprocess
import sys

import pytest

from conftest import subprocess_env
FACIAL = [
    "jaw", "lip.T", "lip.B", "lip_corner.L", "lip_corner.R", "cheek.L", "cheek.R",
    "brow_inner.L", "brow_inner.R", "brow_outer.L", "brow_outer.R",
    "lid.T.L", "lid.B.L", "lid.T.R", "lid.B.R", "eye.L", "eye.R",
]

pytestmark = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy is not installed")

# Prelude of every inspection script: load a .blend, pose bones, read evaluated world-space vertices.
PRELUDE = r'''
import hashlib, json, math, sys
import bpy
import numpy as np
from mathutils import Quaternion, Vector

def load(path):
    bpy.ops.wm.open_mainfile(filepath=path)
    return bpy.data.objects["Armature"]

def skinned():
    return sorted((o for o in bpy.data.objects if o.type == "MESH"
                   and any(m.type == "ARMATURE" for m in o.modifiers)), key=lambda o: o.name)

def evaluated():
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    out = {}
    for o in skinned():
        e = o.evaluated_get(dg)
        m = e.to_mesh()
        co = np.empty(len(m.vertices) * 3)
        m.vertices.foreach_get("co", co)
        e.to_mesh_clear()
        mw = np.array(e.matrix_world)
        out[o.name] = co.reshape(-1, 3) @ mw[:3, :3].T + mw[:3, 3]
    return out

def pose(arm, bone, degrees, axis=(1.0, 0.0, 0.0)):
    arm.pose.bones[bone].rotation_quaternion = Quaternion(axis, math.radians(degrees))

def ray_material(origin, direction=(0.0, 1.0, 0.0)):
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    hit, _loc, _n, index, obj, _m = bpy.context.scene.ray_cast(dg, Vector(origin), Vector(direction))
    if not hit:
        return None, None
    mesh = obj.evaluated_get(dg).data
    return obj.name, mesh.materials[mesh.polygons[index].material_index].name

def result(value):
    print("RESULT " + json.dumps(value))
'''


def build(out: pathlib.Path) -> pathlib.Path:
    proc = subprocess.run(
        [sys.executable, "-m", "rigfit_renderer.sample_rig", "--out", str(out)],
        env=subprocess_env(), capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert out.is_file()
    return out


def run_bpy(body: str, *args: str):
    """Run PRELUDE + body in a fresh Python with bpy; return the value it passed to result()."""
    proc = subprocess.run(
        [sys.executable, "-c", PRELUDE + body, *args],
        env=subprocess_env(), capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> pathlib.Path:
    return build(tmp_path_factory.mktemp("sample_rig") / "sample.blend")


def test_build_is_deterministic(rig, tmp_path):
    second = build(tmp_path / "again.blend")
    hashes = run_bpy(r'''
out = []
for path in sys.argv[1:]:
    arm = load(path)
    h = hashlib.sha256()
    for name, co in sorted(evaluated().items()):
        obj = bpy.data.objects[name]
        h.update(name.encode())
        h.update(np.ascontiguousarray(co, dtype=np.float64).tobytes())
        groups = [vg.name for vg in obj.vertex_groups]
        for v in obj.data.vertices:
            h.update(repr(sorted((groups[g.group], g.weight) for g in v.groups)).encode())
    for b in arm.data.bones:
        h.update(repr((b.name, b.parent.name if b.parent else None, tuple(b.head_local),
                       tuple(b.tail_local), [tuple(r) for r in b.matrix_local])).encode())
    out.append(h.hexdigest())
result(out)
''', str(rig), str(second))
    assert hashes[0] == hashes[1]


def test_structure_counts_and_contract(rig):
    info = run_bpy(r'''
arm = load(sys.argv[1])
meshes = skinned()
head = arm.data.bones["head"]
eye_co = {s: np.array([tuple(v.co) for v in bpy.data.objects["Eye." + s].data.vertices]) for s in "LR"}
eye_centres = {s: (co.min(0) + co.max(0)) / 2 for s, co in eye_co.items()}  # bounding-box centre
unweighted = {}
for o in meshes:
    names = {vg.index: vg.name for vg in o.vertex_groups}
    bad = sum(1 for v in o.data.vertices
              if sum(g.weight for g in v.groups if names[g.group] in arm.data.bones) <= 0.0)
    if bad:
        unweighted[o.name] = bad
result({
    "vertices": sum(len(o.data.vertices) for o in meshes),
    "all_meshes_skinned": sorted(o.name for o in bpy.data.objects if o.type == "MESH") ==
                          sorted(o.name for o in meshes),
    "modifier_targets": sorted({m.object.name for o in meshes for m in o.modifiers if m.type == "ARMATURE"}),
    "armatures": [o.name for o in bpy.data.objects if o.type == "ARMATURE"],
    "bones": [b.name for b in arm.data.bones],
    "below_head": [b.name for b in head.children_recursive],
    "jaw_children": [b.name for b in arm.data.bones["jaw"].children],
    "all_deform": all(b.use_deform for b in arm.data.bones),
    "constraints": sum(len(pb.constraints) for pb in arm.pose.bones),
    "drivers": sum(len(idb.animation_data.drivers) for coll in (bpy.data.objects, bpy.data.armatures,
                   bpy.data.meshes) for idb in coll if idb.animation_data),
    "texts": len(bpy.data.texts),
    "pose_identity": all(pb.rotation_mode == "QUATERNION" and tuple(pb.rotation_quaternion) == (1, 0, 0, 0)
                         and tuple(pb.location) == (0, 0, 0) and tuple(pb.scale) == (1, 1, 1)
                         for pb in arm.pose.bones),
    "eye_head_offset": max(float(np.linalg.norm(np.array(arm.data.bones[b + s].head_local) - eye_centres[s]))
                           for b in ("eye.", "lid.T.", "lid.B.") for s in "LR"),
    "unweighted": unweighted,
    "local_x": [list(arm.data.bones[b].matrix_local.col[0][:3]) for b in ("jaw", "eye.L", "lid.T.L")],
})
''', str(rig))
    assert info["vertices"] >= 3000
    assert info["all_meshes_skinned"]
    assert info["armatures"] == ["Armature"] and info["modifier_targets"] == ["Armature"]
    for name in ["root", "neck", "head", *FACIAL]:
        assert name in info["bones"], name
    assert set(FACIAL) <= set(info["below_head"]) and len(info["below_head"]) >= 15
    assert "lip.B" in info["jaw_children"]
    assert info["all_deform"] and info["constraints"] == 0 and info["drivers"] == 0 and info["texts"] == 0
    assert info["pose_identity"]
    assert info["eye_head_offset"] < 1e-4
    assert info["unweighted"] == {}
    for axis in info["local_x"]:  # documented: local X is world +X, so +X rotation opens / looks down
        assert axis == pytest.approx([1.0, 0.0, 0.0], abs=1e-5)


def test_jaw_opens_lower_face_only(rig):
    moved = run_bpy(r'''
arm = load(sys.argv[1])
rest = evaluated()
skin = rest["Skin"]
chin = np.array(arm.data.bones["jaw"].tail_local)
eye_z = arm.data.bones["eye.L"].head_local.z
lip_b = np.array(arm.data.bones["lip.B"].head_local)
mouth_before = ray_material(lip_b + (0.0, -0.2, 0.0))
pose(arm, "jaw", 15.0)
posed = evaluated()
d = posed["Skin"] - skin
lower = np.linalg.norm(skin - chin, axis=1) < 0.025
forehead = skin[:, 2] > eye_z + 0.035
result({
    "lower_count": int(lower.sum()), "lower_dz": float(d[lower, 2].mean()),
    "forehead_count": int(forehead.sum()),
    "forehead_max": float(np.linalg.norm(d[forehead], axis=1).max()),
    "mouth_before": mouth_before, "mouth_after": ray_material(lip_b + (0.0, -0.2, 0.0)),
})
''', str(rig))
    assert moved["lower_count"] > 20 and moved["lower_dz"] < -0.005
    assert moved["forehead_count"] > 200 and moved["forehead_max"] < 1e-6
    assert moved["mouth_before"] == ["Skin", "lips"]  # closed: the lower lip
    assert moved["mouth_after"][1] == "mouth"  # open: the dark cavity behind the lips


def test_every_facial_bone_moves_only_its_region(rig):
    report = run_bpy(r'''
arm = load(sys.argv[1])
rest = evaluated()
out = {}
for bone in arm.data.bones["head"].children_recursive:
    pose(arm, bone.name, 15.0)
    posed = evaluated()
    pose(arm, bone.name, 0.0)
    head = np.array(bone.head_local)
    far_max, moved_max = 0.0, 0.0
    for name, co in rest.items():
        d = np.linalg.norm(posed[name] - co, axis=1)
        moved_max = max(moved_max, float(d.max()))
        far = np.linalg.norm(co - head, axis=1) > 0.08
        if far.any():
            far_max = max(far_max, float(d[far].max()))
    out[bone.name] = [moved_max, far_max]
result(out)
''', str(rig))
    assert len(report) >= 15
    for bone, (moved, far) in report.items():
        assert moved > 5e-4, f"{bone} moves nothing"
        if bone not in ("jaw", "lip.B"):  # the jaw chain legitimately moves the chin and under-chin
            assert far < 1e-6, f"{bone} moves vertices {far * 1000:.2f} mm more than 8 cm away"


def test_lids_close_over_the_eyes(rig):
    hits = run_bpy(r'''
arm = load(sys.argv[1])
out = {}
for s in "LR":
    front = np.array(arm.data.bones["eye." + s].head_local) + (0.0, -0.2, 0.0)
    out["open." + s] = ray_material(front)
    pose(arm, "lid.T." + s, 30.0)
    pose(arm, "lid.B." + s, -25.0)
    out["closed." + s] = [ray_material(front + (0.0, 0.0, dz))[0] for dz in (-0.004, 0.0, 0.004)]
result(out)
''', str(rig))
    for s in "LR":
        assert hits["open." + s] == [f"Eye.{s}", "pupil"]
        assert all(name is not None and name.startswith("Lid.") for name in hits["closed." + s]), hits
