"""Registration of real rigs (real bpy, through the `rigfit register` CLI): controls, exclusions, facing,
camera, impact maps, locality and determinism of renders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import rigfit_cli, subprocess_env
from rigfit_proto.registration import Registration

HERE = Path(__file__).parent


def load(folder: Path) -> Registration:
    return Registration.load(folder)


def controls(reg: Registration) -> dict:
    return {c.name: c for c in reg.facial_controls}


def excluded(reg: Registration) -> dict:
    return {e.name: e.reason for e in reg.excluded_bones}


def test_sample_rig(registered):
    folder = registered("sample")
    reg = load(folder)
    ctl = controls(reg)
    assert reg.head_bone == "head" and reg.forward_axis == "-Y"
    assert len(ctl) >= 15
    for name in ("jaw", "lip.T", "lip.B", "lip_corner.L", "cheek.R", "brow_inner.L", "lid.T.L", "lid.B.R", "eye.L"):
        assert name in ctl, name
    eye = ctl["eye.L"]
    assert eye.kind == "eye" and eye.search_space.location == ((0, 0), (0, 0), (0, 0))
    assert any(hi > 0 for _, hi in eye.search_space.rotation_euler_deg)
    jaw = ctl["jaw"].search_space
    assert all(lo < 0 < hi for lo, hi in jaw.rotation_euler_deg)
    assert reg.render.engine == "RIGFIT_OFFSCREEN" and reg.camera.resolution == (256, 256)
    neutral = cv2.imread(str(folder / "neutral.png"), cv2.IMREAD_UNCHANGED)
    assert neutral.shape == (256, 256, 3) and neutral.std() > 10  # a face, not a blank frame
    impact = cv2.imread(str(folder / ctl["brow_inner.L"].impact_map), cv2.IMREAD_UNCHANGED)
    assert impact.dtype == np.uint16 and impact.shape == (256, 256) and impact.max() > 30000
    # the impact tree mirrors the hierarchy: lip.B hangs below jaw
    tree = json.loads((folder / "registration.json").read_text())["impact_tree"]
    assert tree["name"] == "head"
    jaw_node = next(n for n in tree["children"] if n["name"] == "jaw")
    assert "lip.B" in [n["name"] for n in jaw_node["children"]]


def test_kaiju(registered):
    reg = load(registered("kaiju"))
    ctl = controls(reg)
    assert reg.head_bone == "Head" and reg.forward_axis == "-Y"
    assert "Chin" in ctl and ctl["Chin"].parent == "Nose" and ctl["Chin"].weighted
    assert excluded(reg).get("Head.tip") == "unweighted end/tip leaf"
    assert "Icosphere" not in reg.model_extra["skinned_meshes"]
    assert reg.rig.file == "kaiju-base.glb" and len(reg.rig.sha256) == 64


def test_godette(registered):
    reg = load(registered("godette"))
    ctl = controls(reg)
    ex = excluded(reg)
    assert reg.head_bone == "head_Armature" and reg.forward_axis == "+Y"
    brows = {"brow1.l_Armature", "brow2.l_Armature", "brow1.r_Armature", "brow2.r_Armature"}
    assert brows <= set(ctl)
    hair = [b for b in ex if b.startswith(("FrontHair_", "HairBall_"))]
    assert len(hair) == 14 and all(ex[b] == "hair/spring bone" for b in hair)
    assert not any(b.startswith(("FrontHair_", "HairBall_")) for b in ctl)
    assert len(reg.shape_keys) == 15 and reg.shape_keys[0].mesh == "Face"
    assert reg.render.color_type == "TEXTURE"


def test_rigify(registered):
    reg = load(registered("rigify"))
    ctl = controls(reg)
    ex = excluded(reg)
    for name in ("jaw_master", "lips.L", "brow.T.L.001", "lid.T.L.002", "nose_master"):
        assert name in ctl, name
        assert not ctl[name].weighted  # controls of a control rig carry no weights of their own
    assert not any(b.startswith(("DEF-", "MCH-", "ORG-")) for b in ctl)
    assert any(b.startswith("DEF-") for b in ex) and any(b.startswith("MCH-") for b in ex)
    assert ctl["master_eye.L"].kind == "eye"
    assert reg.forward_axis == "-Y"


@pytest.mark.parametrize("rig", ["kaiju", "godette"])
def test_camera_reproduces_neutral(rig, registered, tmp_path):
    """Anyone can reproduce neutral.png from registration.json: a plain glTF import plus the recorded
    camera and render settings gives the same image."""
    from conftest import RIG_FILES

    folder = registered(rig)
    reg = load(folder)
    m = np.asarray(reg.camera.matrix_world)
    fwd = {"+X": [1, 0, 0], "-X": [-1, 0, 0], "+Y": [0, 1, 0], "-Y": [0, -1, 0]}[reg.forward_axis]
    assert np.allclose(-m[:3, 2], -np.asarray(fwd), atol=1e-6)  # looks along local -Z, at the face
    src = RIG_FILES[rig]
    glb = tmp_path / "rig.glb"
    glb.write_bytes(src.read_bytes())
    out = tmp_path / "again.png"
    subprocess.run([sys.executable, str(HERE / "reproduce_script.py"), str(glb), str(folder), str(out)], check=True,
                   capture_output=True, timeout=300, env=subprocess_env())
    again = cv2.imread(str(out)).astype(int)
    neutral = cv2.imread(str(folder / "neutral.png")).astype(int)
    assert again.shape == neutral.shape
    assert np.abs(again - neutral).max(axis=2).mean() < 1.0  # mean abs difference below 1 level
    assert (neutral.max(axis=2) > 0).mean() > 0.2  # the face fills a good part of the frame


def test_search_space_honours_locks_and_limits(tmp_path, sample_rig_blend):
    """A locked channel gets [0, 0]; a Limit Rotation constraint narrows the default."""
    script = tmp_path / "lock.py"
    edited = tmp_path / "locked.blend"
    script.write_text(f"""
import bpy, math
bpy.ops.wm.open_mainfile(filepath={str(sample_rig_blend)!r}, use_scripts=False)
pb = bpy.data.objects["Armature"].pose.bones["jaw"]
pb.lock_location = (True, True, True)
pb.lock_rotation[1] = True
c = pb.constraints.new("LIMIT_ROTATION")
c.use_limit_x = True; c.min_x = math.radians(-5); c.max_x = math.radians(12); c.owner_space = "LOCAL"
bpy.ops.wm.save_as_mainfile(filepath={str(edited)!r})
""")
    subprocess.run([sys.executable, str(script)], check=True, capture_output=True, timeout=120, env=subprocess_env())
    out = tmp_path / "reg"
    subprocess.run([str(rigfit_cli()), "register", str(edited), "--out", str(out)], check=True,
                   capture_output=True, timeout=300, env=subprocess_env())
    ss = controls(load(out))["jaw"].search_space
    assert ss.location == ((0, 0), (0, 0), (0, 0))
    assert ss.rotation_euler_deg[1] == (0, 0)
    assert ss.rotation_euler_deg[0] == pytest.approx((-5, 12), abs=1e-3)
    assert ss.rotation_euler_deg[2][0] < 0 < ss.rotation_euler_deg[2][1]


def test_no_facial_controls_warns(tmp_path):
    """A head bone with nothing below it registers with an empty list and a clear warning."""
    out = tmp_path / "reg"
    from conftest import RIG_FILES

    rig = RIG_FILES["kaiju"]
    proc = subprocess.run([str(rigfit_cli()), "register", str(rig), "--out", str(out), "--exclude", "^(Nose|Chin|Chin_Tip|Head.tip)$"],
                          capture_output=True, text=True, timeout=300, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    reg = load(out)
    assert reg.facial_controls == []
    assert any("no facial controls" in w for w in reg.warnings)
    assert "no facial controls" in proc.stderr


def _locality(folder: Path, tmp_path: Path) -> dict:
    out = tmp_path / f"{folder.name}-locality.json"
    subprocess.run([sys.executable, str(HERE / "locality_script.py"), str(folder), str(out)], check=True,
                   capture_output=True, timeout=600, env=subprocess_env())
    return json.loads(out.read_text())


@pytest.mark.parametrize("rig", ["sample", "kaiju", "godette"])
def test_locality_and_determinism(rig, registered, tmp_path):
    """For a pose of one control, >= 90% of the changed pixels lie inside the dilated impact maps of that
    control and its descendants; fresh random poses render identically twice."""
    result = _locality(registered(rig), tmp_path)
    assert all(result["repeat_identical"])
    moved = 0
    for name, r in result["controls"].items():
        if r["changed"] >= 20:
            moved += 1
            assert r["inside"] >= 0.9 * r["changed"], (name, r)
    assert moved >= len(result["controls"]) // 2  # the poses really moved the face


def test_locality_control_rig(registered, tmp_path):
    """A control rig's controls carry no weights: their influence maps (what probing moved) localise them."""
    result = _locality(registered("rigify"), tmp_path)
    assert all(result["repeat_identical"])
    checked = [r for r in result["controls"].values() if r["changed"] >= 20]
    assert len(checked) >= 30
    for r in checked:
        assert r["inside_influence"] >= 0.9 * r["changed"], r
