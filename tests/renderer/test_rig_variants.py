"""Registration across classes of rigs, on variants of real rigs (rigfit_renderer.variants): units and object
scale, a head found by structure, a jaw that moves the face only through a weighted child, missing textures."""
import json
import subprocess
from pathlib import Path

import pytest

from conftest import RIG_FILES, rigfit_cli, run_python, subprocess_env
from rigfit_proto.job import resolve_method


def _register(rig: Path, out: Path) -> dict:
    proc = subprocess.run([str(rigfit_cli()), "register", str(rig), "--out", str(out)], capture_output=True,
                          text=True, timeout=300, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads((out / "registration.json").read_text())


@pytest.fixture(scope="module")
def variant(sample_rig_blend, tmp_path_factory):
    root = tmp_path_factory.mktemp("variants")
    done = {}

    def get(name: str, rig: Path = sample_rig_blend, folder: bool = False):
        """The variant's registration.json; `folder`: (it, the registration's folder)."""
        out = root / f"{rig.stem}-{name.replace(':', '_')}.blend"
        if (name, rig) not in done:
            run_python(["-m", "rigfit_renderer.variants", rig, name, out], timeout=300)
            done[name, rig] = _register(out, root / f"reg-{out.stem}")
        return (done[name, rig], root / f"reg-{out.stem}") if folder else done[name, rig]
    return get


@pytest.fixture(scope="module")
def base(registered):
    return json.loads((registered("sample") / "registration.json").read_text())


@pytest.mark.parametrize("units", ["units:0.1", "units:100"])
def test_units_give_the_same_registration_in_the_rigs_own_terms(base, variant, units):
    s = float(units.split(":")[1])
    reg = variant(units)
    assert reg["head_bone"] == base["head_bone"] and reg["face_height"] == pytest.approx(base["face_height"], rel=1e-3)
    got = {c["name"]: c["search_space"] for c in reg["facial_controls"]}
    want = {c["name"]: c["search_space"] for c in base["facial_controls"]}
    assert got.keys() == want.keys()
    for name, sp in want.items():  # location in the bone's own units: 1/s as many of them; rotation unchanged
        for (lo, hi), (lo2, hi2) in zip(sp["location"], got[name]["location"]):
            assert lo2 * s == pytest.approx(lo, rel=1e-3, abs=1e-9) and hi2 * s == pytest.approx(hi, rel=1e-3, abs=1e-9)
        assert got[name]["rotation_euler_deg"] == sp["rotation_euler_deg"]
    assert reg["rig_model"]["exact"], reg["rig_model"]


def test_a_head_without_a_head_name_is_found_by_structure(base, variant):
    reg = variant("no_head_name")
    assert reg["head_bone"] == "bone_000"  # the renamed `head`
    assert {c["name"] for c in reg["facial_controls"]} == {c["name"] for c in base["facial_controls"]}
    assert any("no bone is named like a head" in w and "bone_000" in w for w in reg["warnings"])


def test_an_unweighted_jaw_with_a_weighted_child_is_a_control(variant):
    """The jaw moves the face through its child; the child at its pivot is the jaw's skin, not a second control
    for the same motion (it fitted worse: docs/zoo.md)."""
    reg = variant("jaw_children")
    jaw = next(c for c in reg["facial_controls"] if c["name"] == "jaw")
    assert not jaw["weighted"] and jaw["moves_vertices"] > 0
    assert not any(c["name"] == "jaw_skin" for c in reg["facial_controls"])
    (skin,) = [e for e in reg["excluded_bones"] if e["name"] == "jaw_skin"]
    assert skin["reason"] == "the skin of its parent jaw, at its pivot: jaw moves it"


def test_missing_textures_render_as_untextured_with_file_names_only(variant):
    reg = variant("no_textures", RIG_FILES["godette"])
    assert reg["render"]["color_type"] == "VERTEX" and reg["render"]["skin_pattern"]
    warning = next(w for w in reg["warnings"] if "image texture(s) not found" in w)
    assert "/" not in warning.split(":", 1)[1].split("(")[0], warning  # file names, no folder
    assert not any("could not be packed" in w for w in reg["warnings"]), reg["warnings"]


SHARE_MATERIAL = """
import sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
skinned = [o for o in bpy.data.objects if o.type == "MESH" and o.find_armature() and o.material_slots]
textured = next(m for o in skinned for s in o.material_slots if (m := s.material) and m.use_nodes
                and any(n.type == "TEX_IMAGE" and n.image for n in m.node_tree.nodes))
for o in skinned[:2]:  # two meshes show one material whose image is missing
    for s in o.material_slots:
        s.material = textured
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
"""


def test_a_missing_texture_in_a_material_that_meshes_share_is_dropped_once(tmp_path):
    """A material shared by meshes (an FBX round trip, sumerian_cristine) held the same image node twice: the
    second visit found it already dropped and registration failed with an AttributeError."""
    no_tex = tmp_path / "godette-no_textures.blend"
    run_python(["-m", "rigfit_renderer.variants", RIG_FILES["godette"], "no_textures", no_tex], timeout=300)
    shared = tmp_path / "godette-shared.blend"
    run_python(["-c", SHARE_MATERIAL, no_tex, shared], timeout=300)
    reg = _register(shared, tmp_path / "reg")
    assert any("image texture(s) not found" in w for w in reg["warnings"]), reg["warnings"]


@pytest.mark.parametrize("rig", ["sample", "rocketbox_f01", "rigify"])  # object scale 1; 0.01 (an FBX in cm);
# a control rig (Stretch To rest lengths, Limit Distance in the rig's space: its units:0.01 collapsed to a line)
def test_size_variants_keep_a_neutral_pose_that_moves_bones_by_a_location(rig, request, tmp_path):
    """Blender's apply-scale scales the bones but not the pose: a neutral with bone locations (an FBX import
    leaves some) came out of `units:100` 16 mm away from its base (rocketbox_f01), a different neutral; nor
    a constraint's lengths (a Rigify rig)."""
    out = tmp_path / "result.json"
    variants = ["units:100", "units:0.01", "applied:0.1", "parent_empty", "rotated"]
    fixture = {"sample": "sample_rig_blend", "rigify": "rigify_blend"}.get(rig)
    path = request.getfixturevalue(fixture) if fixture else RIG_FILES[rig]
    run_python([Path(__file__).with_name("variant_neutral_script.py"), path, tmp_path, out, *variants], timeout=300)
    result = json.loads(out.read_text())
    if rig != "rigify":  # its weighted bones follow constraints: a location on them moves nothing
        assert result["offset"] > 1e-3, result  # the posed locations do move the mesh
    for v in variants:
        assert result[v] < 1e-5, (v, result)


def test_dual_quaternion_skinning_is_fitted_on_its_lbs_model_as_an_approximation(variant, tmp_path):
    """Preserve volume (dual quaternions) is not LBS: such a rig was render-only (the approximator: ratio2d
    1.07 on medium GTs, worse than neutral); its LBS model is close, so flow fits on it and renders correct."""
    reg, folder = variant("preserve_volume", folder=True)
    rm = reg["rig_model"]
    assert not rm["exact"] and "preserve volume" in rm["reason"] and rm["kind"] == "lbs", rm
    assert 0 < rm["heldout_error"]["mean_face"] < 0.01 and not (folder / "channel_model.npz").exists()
    assert resolve_method(None, reg) == "flow"
    assert any("linear blend skinning model as an approximation" in w for w in reg["warnings"])
    pose = tmp_path / "jaw.json"  # the jaw open 18 degrees about X
    pose.write_text(json.dumps({"bones": {"jaw": {"rotation_quaternion": [0.9877, 0.1564, 0.0, 0.0]}}}))
    cli = [str(rigfit_cli())]
    for args in (["render", folder, "--pose", pose, "--out", tmp_path / "f1.png"],
                 ["fit", folder, tmp_path / "f1.png", "--out", tmp_path / "anim.json"]):
        proc = subprocess.run(cli + list(map(str, args)), capture_output=True, text=True, timeout=600,
                              env=subprocess_env())
        assert proc.returncode == 0, proc.stderr[-2000:]
    (frame,) = json.loads((tmp_path / "anim.json").read_text())["frames"]
    assert frame["bones"]["jaw"]["rotation_quaternion"][1] > 0.12, frame["bones"]["jaw"]  # GT x = 0.156


def test_a_subdivision_after_the_armature_is_turned_off_and_named(base, variant):
    """A Subdivision Surface after the Armature modifier evaluated 4x the vertices the weights hold:
    registration failed with an IndexError traceback. Now it is off for rigfit, the rig model is exact."""
    reg = variant("subdivision")
    assert {c["name"] for c in reg["facial_controls"]} == {c["name"] for c in base["facial_controls"]}
    assert reg["rig_model"]["exact"], reg["rig_model"]
    assert any("off for registration, fitting" in w and "Subsurf 'Subdivision'" in w for w in reg["warnings"])


MIRROR_FIRST = """
import sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
o = bpy.data.objects["Eye.L"]
o.modifiers.new("Mirror", "MIRROR")
o.modifiers.move(len(o.modifiers) - 1, 0)  # before the Armature modifier
if sys.argv[3] == "keys":
    o.shape_key_add(name="Basis")
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
"""


def test_a_mirror_before_the_armature_is_applied_or_refused_in_one_line(sample_rig_blend, tmp_path):
    for case in ("plain", "keys"):
        rig = tmp_path / f"mirror-{case}.blend"
        run_python(["-c", MIRROR_FIRST, sample_rig_blend, rig, case], timeout=300)
        proc = subprocess.run([str(rigfit_cli()), "register", str(rig), "--out", str(tmp_path / f"reg-{case}")],
                              capture_output=True, text=True, timeout=300, env=subprocess_env())
        if case == "plain":
            assert proc.returncode == 0, proc.stderr[-2000:]
            reg = json.loads((tmp_path / "reg-plain" / "registration.json").read_text())
            assert any("applied: Mirror 'Mirror' on 'Eye.L'" in w for w in reg["warnings"]), reg["warnings"]
        else:
            assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
            (line,) = [ln for ln in proc.stderr.splitlines() if "error" in ln]
            assert "Mirror 'Mirror' on 'Eye.L'" in line and "apply them in Blender" in line, line


def test_meshes_parented_to_bones_are_skinned_to_them(base, variant):
    """Eyeballs parented to their bones (no Armature modifier) were invisible to rigfit: the eye bones moved
    nothing it saw and were left out (15 controls of 17). They are skinned rigidly at import: the same motion."""
    reg, folder = variant("bone_parented", folder=True)
    assert [c["name"] for c in reg["facial_controls"]] == [c["name"] for c in base["facial_controls"]]
    assert {"Eye.L", "Eye.R"} <= set(reg["skinned_meshes"]) and reg["rig_model"]["exact"], reg["rig_model"]
    assert any("parented to a bone are skinned to it" in w and "Eye.L (eye.L)" in w for w in reg["warnings"])


def test_shape_keys_a_driver_sets_or_that_are_muted_are_not_fitted(sample_rig_blend, tmp_path):
    """A corrective the jaw drives was registered as a fittable key: setting it did nothing in Blender (the
    driver wins) while the rig model moved vertices with it. It is left to its driver, and the rig model says
    what it cannot reproduce."""
    rig = tmp_path / "keys.blend"
    run_python([Path(__file__).with_name("driven_keys_script.py"), sample_rig_blend, rig], timeout=300)
    reg = _register(rig, tmp_path / "reg")
    assert [k["name"] for k in reg["shape_keys"]] == ["Smile"], reg["shape_keys"]
    assert any("driven by the rig are not fitted" in w and "Skin/JawCorrective" in w for w in reg["warnings"])
    rm = reg["rig_model"]
    assert not rm["exact"] and "drivers on shape keys" in rm["reason"] and rm.get("kind"), rm


ARMATURE_PARENT = """
import sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
for o in bpy.data.objects:
    if o.type == "MESH":
        for md in [m for m in o.modifiers if m.type == "ARMATURE"]:
            o.modifiers.remove(md)
        o.parent_type = "ARMATURE"  # Blender deforms it through its parent (no modifier)
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
"""


def test_meshes_deformed_through_an_armature_parent_register_as_skinned(base, sample_rig_blend, tmp_path):
    """An old-style rig (parent type ARMATURE, no Armature modifier) was refused: "deforms no mesh"."""
    rig = tmp_path / "armature-parent.blend"
    run_python(["-c", ARMATURE_PARENT, sample_rig_blend, rig], timeout=300)
    reg = _register(rig, tmp_path / "reg")
    assert [c["name"] for c in reg["facial_controls"]] == [c["name"] for c in base["facial_controls"]]
    assert reg["rig_model"]["exact"] and "Skin" in reg["skinned_meshes"], reg["rig_model"]
    assert any("through their armature parent" in w for w in reg["warnings"]), reg["warnings"]


def test_see_through_shells_are_not_drawn_opaque_under_the_skin_pattern(registered, variant):
    """Workbench draws vertex colours opaque whatever the material's alpha: a cornea over each eyeball (alpha
    0.2, black) turned the untextured sample rig's eyes black (sumerian_alien's shells did it to its eyes)."""
    import numpy as np
    from PIL import Image

    reg, folder = variant("eye_shell", folder=True)
    assert any(m.endswith("_cornea") for m in reg["skinned_meshes"]), reg["skinned_meshes"]  # still registered
    assert reg["render"]["skin_pattern"] is not None and len(reg["facial_controls"]) > 0
    got = np.asarray(Image.open(folder / "neutral.png").convert("RGB"), np.int16)
    want = np.asarray(Image.open(registered("sample") / "neutral.png").convert("RGB"), np.int16)
    diff = np.abs(got - want)
    assert diff.mean() < 0.05 and (diff.max(axis=2) > 16).mean() == 0, (diff.mean(), diff.max())
