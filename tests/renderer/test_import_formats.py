"""Rig formats beyond .glb through the real CLI: .fbx, a zip of .glb + texture, a zipped .gltf + .bin."""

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


@pytest.fixture(scope="module")
def kaiju_exports(tmp_path_factory) -> dict[str, Path]:
    """kaiju exported by bpy (in a subprocess) as .fbx and as GLTF_SEPARATE (.gltf + .bin + textures)."""
    folder = tmp_path_factory.mktemp("kaiju_exports")
    (folder / "fbx").mkdir()
    (folder / "gltf").mkdir()
    script = (
        "import sys, bpy\n"
        "src, fbx, gltf = sys.argv[1:4]\n"
        "bpy.ops.wm.read_factory_settings(use_empty=True)\n"
        "bpy.ops.import_scene.gltf(filepath=src)\n"
        "bpy.ops.export_scene.fbx(filepath=fbx, add_leaf_bones=False)\n"
        "bpy.ops.export_scene.gltf(filepath=gltf, export_format='GLTF_SEPARATE', export_animations=False)\n"
    )
    fbx, gltf = folder / "fbx" / "kaiju.fbx", folder / "gltf" / "kaiju.gltf"
    run_python(["-c", script, KAIJU, fbx, gltf], timeout=TIMEOUT_S)
    assert fbx.is_file() and fbx.stat().st_size > 1000
    assert gltf.is_file() and (folder / "gltf" / "kaiju.bin").is_file()
    return {"fbx": fbx, "gltf_dir": folder / "gltf"}


# -- other formats ----------------------------------------------------------------------------------
def test_fbx_rig(kaiju_exports, kaiju_reg, tmp_path):
    out = tmp_path / "reg"
    proc = assert_ok(rigfit("register", kaiju_exports["fbx"], "--out", out, cwd=tmp_path))
    summary = json.loads(proc.stdout)
    assert summary["head_bone"] == "Head"
    reg = json.loads((out / "registration.json").read_text())
    assert reg["head_bone"] == "Head" and reg["rig"]["file"] == "kaiju.fbx"
    assert set(controls_of(out)) == set(controls_of(kaiju_reg))


def test_zip_with_glb_and_texture(kaiju_reg, tmp_path):
    rig = _zip(tmp_path / "kaiju.zip", [("kaiju/kaiju-base.glb", KAIJU.read_bytes()),
                                        ("kaiju/textures/dummy.png", minimal_png())])
    out = tmp_path / "reg"
    summary = json.loads(assert_ok(rigfit("register", rig, "--out", out, cwd=tmp_path)).stdout)
    assert summary["head_bone"] == "Head"
    assert controls_of(out) == controls_of(kaiju_reg)
    assert summary["facial_controls"] == controls_of(kaiju_reg)


def test_zipped_gltf_separate(kaiju_exports, kaiju_reg, tmp_path):
    folder = kaiju_exports["gltf_dir"]
    files = sorted(p for p in folder.iterdir() if p.is_file())
    assert {".gltf", ".bin"} <= {p.suffix for p in files}
    rig = _zip(tmp_path / "kaiju_gltf.zip", [(p.name, p.read_bytes()) for p in files])
    out = tmp_path / "reg"
    summary = json.loads(assert_ok(rigfit("register", rig, "--out", out, cwd=tmp_path)).stdout)
    assert summary["head_bone"] == "Head"
    assert set(controls_of(out)) == set(controls_of(kaiju_reg))
