"""Bad input through the real `rigfit` CLI: every refusal is ONE clean line, nothing leaks out of --out,
Python embedded in a user's .blend never runs, (the other formats: test_import_formats.py).

Each case runs `.venv/bin/rigfit` in a subprocess inside its own case folder:

    CASE/in/...   the input (a copy, so a zip slip or a stray write would show up next to it)
    CASE/out      --out
    CASE/tmp      TMPDIR of the process (where the importer extracts zips): must be empty afterwards
    CASE/cwd      the working directory: must stay empty

and "nothing written outside --out" means: after the run, every file that differs from the snapshot
taken before lies under CASE/out.
"""

from __future__ import annotations

import json
import os
import stat
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import pytest

from conftest import FIXTURES, REPO, run_python, subprocess_env

from cli_cases import (  # noqa: F401  (kaiju_reg is a fixture)
    RIGFIT, KAIJU, TIMEOUT_S, PREFIX, _env, rigfit, assert_clean_error, assert_ok, snapshot, Case, minimal_png,
    controls_of, kaiju_reg, _zip,
)

# -- module fixtures ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory) -> dict[str, Path]:
    """The files of tests/fixtures/make_bad_inputs.py plus valid_rig.glb, built once (read-only)."""
    folder = tmp_path_factory.mktemp("bad_inputs")
    run_python([FIXTURES / "make_bad_inputs.py", "--out", folder, "--with-valid"], timeout=TIMEOUT_S)
    files = {p.name: p for p in folder.iterdir() if p.is_file()}
    assert {"truncated.glb", "text_as_glb.glb", "mesh_no_armature.glb", "unknown_ext.xyz", "empty.fbx",
            "zip_slip.zip", "two_rigs.zip", "valid_rig.glb"} <= set(files), sorted(files)
    return files


# -- bad rig files --------------------------------------------------------------------------------
# name in make_bad_inputs.py -> words the one-line error must contain
FIXTURE_CASES = {
    "truncated.glb": ["truncated.glb"],
    "text_as_glb.glb": ["text_as_glb.glb"],
    "mesh_no_armature.glb": ["armature"],
    "unknown_ext.xyz": [".xyz"],
    "empty.fbx": ["empty.fbx", "empty"],
    "zip_slip.zip": ["../evil.glb"],
    "two_rigs.zip": ["rig_a.glb", "rig_b.glb"],
}


def assert_no_evil(case: Case) -> None:
    found = sorted(case.root.rglob("evil*.glb")) + sorted(case.root.parent.glob("evil*.glb"))
    assert not found, f"zip slip: {found}"


@pytest.mark.parametrize("name", list(FIXTURE_CASES))
def test_bad_fixture_file(name, bad_inputs, tmp_path):
    case = Case(tmp_path)
    rig = case.add(bad_inputs[name])
    proc = case.run("register", rig, "--out", case.out)
    assert_clean_error(proc, *FIXTURE_CASES[name])
    assert not (case.out / "registration.json").exists()
    assert_no_evil(case)


def _payload(bad_inputs) -> bytes:
    return bad_inputs["valid_rig.glb"].read_bytes()


def test_zip_slip_variants(bad_inputs, tmp_path):
    """Entries that climb out through a subfolder or name an absolute path are refused as well."""
    payload = _payload(bad_inputs)
    for i, entry in enumerate(["sub/../../evil.glb", "/evil_abs.glb", "a/b/../../../evil_deep.glb"]):
        case = Case(tmp_path / f"c{i}")
        rig = _zip(case.inp / "slip.zip", [(zipfile.ZipInfo(entry), payload)])
        assert_clean_error(case.run("register", rig, "--out", case.out), "slip.zip")
        assert_no_evil(case)


def test_missing_file(tmp_path):
    case = Case(tmp_path)
    proc = case.run("register", case.inp / "nope.glb", "--out", case.out)
    assert_clean_error(proc, "nope.glb")


def test_folder_that_is_not_a_registration(kaiju_reg, tmp_path):
    case = Case(tmp_path)
    folder = case.inp / "just_a_folder"
    folder.mkdir()
    (folder / "notes.txt").write_text("hello\n")
    assert_clean_error(case.run("register", folder, "--out", case.out), "just_a_folder")
    pose = case.add(name="pose.json", data=b'{"bones": {}}')
    png = case.out / "x.png"
    assert_clean_error(case.run("render", folder, "--pose", pose, "--out", png), "just_a_folder")
    assert not png.exists()
    # registration.json without the scene: still not a usable registration
    (folder / "registration.json").write_text((kaiju_reg / "registration.json").read_text())
    assert_clean_error(case.run("render", folder, "--pose", pose, "--out", png), "just_a_folder")
    assert not png.exists()


BOMB_MB = 300


def _write_bomb(path: Path, name: str = "face.glb") -> Path:
    """One entry of BOMB_MB MiB of zeros, deflated while streaming (never held in memory or on disk)."""
    info = zipfile.ZipInfo(name)
    info.compress_type = zipfile.ZIP_DEFLATED
    chunk = bytes(1 << 20)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open(info, "w") as f:
            for _ in range(BOMB_MB):
                f.write(chunk)
    return path


def _case_bytes(case: Case) -> int:
    return sum(p.stat().st_size for p in case.root.rglob("*") if p.is_file())


def test_zip_bomb(tmp_path):
    case = Case(tmp_path)
    bomb = _write_bomb(case.inp / "bomb.zip")
    size = bomb.stat().st_size
    assert size < 1 << 20, size  # ~300 KB
    with zipfile.ZipFile(bomb) as zf:
        assert zf.infolist()[0].file_size == BOMB_MB << 20
    assert_clean_error(case.run("register", bomb, "--out", case.out), "bomb.zip")
    assert _case_bytes(case) < 2 << 20  # nothing was expanded next to it


def test_zip_bomb_lying_about_its_size(tmp_path):
    """The same bomb with the central directory claiming 200 KB: extraction must stop cleanly."""
    case = Case(tmp_path)
    bomb = _write_bomb(case.inp / "liar.zip")
    data = bytearray(bomb.read_bytes())
    cd = data.rfind(b"PK\x01\x02")
    assert cd > 0
    struct.pack_into("<I", data, cd + 24, 200_000)  # uncompressed size in the central directory header
    bomb.write_bytes(bytes(data))
    with zipfile.ZipFile(bomb) as zf:
        assert zf.infolist()[0].file_size == 200_000
    assert_clean_error(case.run("register", bomb, "--out", case.out), "liar.zip")
    assert _case_bytes(case) < 2 << 20


def test_zip_with_symlink_entry(bad_inputs, tmp_path):
    case = Case(tmp_path)
    link = zipfile.ZipInfo("rig.glb")
    link.create_system = 3  # unix, so external_attr carries the mode
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    rig = _zip(case.inp / "link.zip", [(link, b"../../../../etc/passwd")], compression=zipfile.ZIP_STORED)
    with zipfile.ZipFile(rig) as zf:
        assert stat.S_ISLNK(zf.infolist()[0].external_attr >> 16)
    assert_clean_error(case.run("register", rig, "--out", case.out), "rig.glb")
    assert not any(p.is_symlink() for p in case.root.rglob("*"))


def test_zip_with_damaged_entries(bad_inputs, tmp_path):
    """Bad CRC (stored), a broken deflate stream, an 'encrypted' entry, an unknown compression method."""
    payload = _payload(bad_inputs)

    def corrupt(path: Path, fn) -> Path:
        data = bytearray(path.read_bytes())
        fn(data)
        path.write_bytes(bytes(data))
        return path

    def flip_stored(d):  # a byte of the stored payload (after the 30-byte local header and the name)
        d[30 + len("rig.glb") + 100] ^= 0xFF

    def flip_deflated(d):
        for i in range(30 + len("rig.glb") + 50, 30 + len("rig.glb") + 400):
            d[i] ^= 0x5A

    def encrypt_flag(d):
        d[6] |= 1
        d[d.rfind(b"PK\x01\x02") + 8] |= 1

    def method_99(d):
        d[8] = 99
        d[d.rfind(b"PK\x01\x02") + 10] = 99

    for i, (fn, comp) in enumerate([(flip_stored, zipfile.ZIP_STORED), (flip_deflated, zipfile.ZIP_DEFLATED),
                                    (encrypt_flag, zipfile.ZIP_DEFLATED), (method_99, zipfile.ZIP_STORED)]):
        case = Case(tmp_path / f"c{i}")
        rig = corrupt(_zip(case.inp / f"damaged{i}.zip", [("rig.glb", payload)], compression=comp), fn)
        assert_clean_error(case.run("register", rig, "--out", case.out), f"damaged{i}.zip")


@pytest.mark.parametrize("kind", ["png", "random", "truncated", "header_only"])
def test_blend_that_is_not_a_blend(kind, bad_inputs, tmp_path):
    case = Case(tmp_path)
    data = {
        "png": minimal_png(),
        "random": os.urandom(8192),
        "truncated": b"BLENDER-v5" + os.urandom(64),  # looks like a .blend for 10 bytes
        "header_only": b"BLENDER",
    }[kind]
    rig = case.add(name=f"{kind}.blend", data=data)
    assert_clean_error(case.run("register", rig, "--out", case.out), f"{kind}.blend")
    assert not (case.out / "registration.json").exists()


def test_other_bad_rig_files(tmp_path):
    """Garbage behind a valid-looking header / extension, for each importer."""
    cases = {
        "notzip.zip": b"this is not a zip archive\n",
        "empty.gltf": b"{}",
        "broken.gltf": b"{ not json",
        "garbage.glb": b"glTF" + os.urandom(2000),
        "garbage.fbx": b"Kaydara FBX Binary  \x00" + os.urandom(2000),
        "text.vrm": b"not a vrm\n",
        "noext": b"no extension at all\n",
    }
    for i, (name, data) in enumerate(cases.items()):
        case = Case(tmp_path / f"c{i}")
        rig = case.add(name=name, data=data)
        assert_clean_error(case.run("register", rig, "--out", case.out), name)


def test_retry_after_a_failed_register_reuses_out(bad_inputs, tmp_path):
    """A failed run may leave its blender.log in --out; the fixed input then registers into the same --out."""
    case = Case(tmp_path)
    bad = case.add(bad_inputs["truncated.glb"])
    assert_clean_error(case.run("register", bad, "--out", case.out), "truncated.glb")
    good = case.add(bad_inputs["valid_rig.glb"])
    assert_ok(case.run("register", good, "--out", case.out))
    assert (case.out / "registration.json").is_file()


# -- the canary: Python inside a .blend must never run ------------------------------------------------
def _canary_pose(path: Path) -> Path:
    path.write_text(json.dumps({"bones": {"jaw": {"rotation_quaternion": [0.98, 0.2, 0.0, 0.0]}}}))
    return path


def test_canary_register_then_render(canary_blend, tmp_path):
    blend, marker = canary_blend
    out = tmp_path / "reg"
    proc = rigfit("register", blend, "--out", out, cwd=tmp_path)
    assert not marker.exists(), f"Python in the .blend ran during register: {marker.read_text().split()}"
    if proc.returncode != 0:  # refusing the file is acceptable, as long as it is clean
        assert_clean_error(proc)
        return
    assert_ok(proc)
    assert (out / "scene.blend").is_file()
    png = tmp_path / "x.png"
    proc = rigfit("render", out, "--pose", _canary_pose(tmp_path / "pose.json"), "--out", png, cwd=tmp_path)
    assert not marker.exists(), f"Python in the .blend ran during render: {marker.read_text().split()}"
    assert_ok(proc)
    assert png.is_file()


def test_canary_render_straight_from_the_blend(canary_blend, tmp_path):
    """`rigfit render RIG.blend` registers on the fly and then renders: neither step runs the canary."""
    blend, marker = canary_blend
    png = tmp_path / "x.png"
    proc = rigfit("render", blend, "--pose", _canary_pose(tmp_path / "pose.json"), "--out", png, cwd=tmp_path)
    assert not marker.exists(), f"Python in the .blend ran: {marker.read_text().split()}"
    if proc.returncode != 0:
        assert_clean_error(proc)
    else:
        assert png.is_file()


# -- bad poses on a good registration -------------------------------------------------------------
POSES = {
    "unknown_bone": ('{"bones": {"Chinn": {"location": [0, 0, 0]}}}', ["Chinn"]),
    "nan": ('{"bones": {"Chin": {"location": [NaN, 0, 0]}}}', ["Chin", "location", "nan"]),
    "infinity": ('{"bones": {"Chin": {"scale": [1, Infinity, 1]}}}', ["Chin", "scale", "inf"]),
    "quaternion_3": ('{"bones": {"Chin": {"rotation_quaternion": [1, 0, 0]}}}', ["rotation_quaternion", "4"]),
    "quaternion_zero": ('{"bones": {"Chin": {"rotation_quaternion": [0, 0, 0, 0]}}}', ["rotation_quaternion"]),
    "not_json": ("this is not JSON at all {", ["JSON"]),
    "unknown_shape_key": ('{"shape_keys": {"Face/Nope": 0.5}}', ["Face/Nope"]),
    "unknown_channel": ('{"bones": {"Chin": {"rotation_euler": [0, 0, 0]}}}', ["rotation_euler"]),
    "string_value": ('{"bones": {"Chin": {"location": ["0", 0, 0]}}}', ["location"]),
}


def test_good_pose_renders(kaiju_reg, tmp_path):
    pose = tmp_path / "ok.json"
    pose.write_text('{"bones": {"Chin": {"location": [0.001, 0, 0]}}}')
    png = tmp_path / "ok.png"
    assert_ok(rigfit("render", kaiju_reg, "--pose", pose, "--out", png, cwd=tmp_path))
    assert png.is_file() and png.stat().st_size > 100


@pytest.mark.parametrize("kind", list(POSES))
def test_bad_pose(kind, kaiju_reg, tmp_path):
    text, needles = POSES[kind]
    pose = tmp_path / f"{kind}.json"
    pose.write_text(text)
    png = tmp_path / "x.png"
    before = snapshot(kaiju_reg)
    assert_clean_error(rigfit("render", kaiju_reg, "--pose", pose, "--out", png, cwd=tmp_path), *needles)
    assert not png.exists()
    assert snapshot(kaiju_reg) == before, "render changed the registration folder"


def test_missing_pose_file(kaiju_reg, tmp_path):
    assert_clean_error(rigfit("render", kaiju_reg, "--pose", tmp_path / "nope.json", "--out", tmp_path / "x.png"),
                       "nope.json")


# -- register options that name things that are not there ----------------------------------------------
def test_unknown_head_bone(tmp_path):
    case = Case(tmp_path)
    line = assert_clean_error(case.run("register", KAIJU, "--out", case.out, "--head-bone", "Nope"), "'Nope'")
    assert "bone" in line


def test_unknown_armature_lists_the_armatures(tmp_path):
    case = Case(tmp_path)
    assert_clean_error(case.run("register", KAIJU, "--out", case.out, "--armature", "Nope"), "'Nope'", "Armature")


def test_bad_regex(tmp_path):
    case = Case(tmp_path)
    assert_clean_error(case.run("register", KAIJU, "--out", case.out, "--include", "(unclosed"), "--include")


def test_many_small_bombs_refused(tmp_path):
    """2,000 entries of 64 KiB zeros each stay under the per-entry check but add up: refused as a whole."""
    import zipfile as _zf

    z = tmp_path / "many.zip"
    with _zf.ZipFile(z, "w", compression=_zf.ZIP_DEFLATED, compresslevel=9) as zf:
        zf.writestr("rig.glb", b"glTF" + b"\0" * 60)
        block = b"\0" * (64 << 10)
        for i in range(1100):
            zf.writestr(f"pad/{i}.bin", block)
    out = tmp_path / "out"
    proc = subprocess.run([str(Path(sys.executable).parent / "rigfit"), "register", str(z), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert proc.stderr.strip().startswith("rigfit: error:") and "zip bomb" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
