"""Proof that the canary fixture (tests/fixtures/make_canary_blend.py) is a real canary.

A "rigfit never runs Python embedded in a user's .blend" test only means something if the file's
Python demonstrably runs when script auto-execution is allowed. These tests open the canary in
separate bpy subprocesses and check the marker file:

* scripts allowed  -> the marker appears, and each mechanism (registered text block, scripted
  driver) fires on its own;
* scripts disallowed -> no marker, although the rig itself loads.

Measured in bpy 5.0.1 headless: ``wm.open_mainfile(use_scripts=...)`` is what decides. With
``use_scripts=True`` both canaries fire even when the preference
``filepaths.use_scripts_auto_execute`` is False; with ``use_scripts=False`` neither fires even when
the preference is True; with ``use_scripts`` omitted, the preference decides. The text block runs
during the load; the driver at the first depsgraph evaluation (already during the load).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CANARY_SCRIPT = REPO / "tests" / "fixtures" / "make_canary_blend.py"
TIMEOUT_S = 120

# Opens a .blend with the given script settings, forces evaluation, reports what it saw as JSON.
OPENER = r"""
import json, os, sys
import bpy
blend, marker, pref, use_scripts = sys.argv[1], sys.argv[2], sys.argv[3] == "1", sys.argv[4]
bpy.context.preferences.filepaths.use_scripts_auto_execute = pref
kw = {} if use_scripts == "default" else {"use_scripts": use_scripts == "1"}
bpy.ops.wm.open_mainfile(filepath=blend, load_ui=False, **kw)
scene = bpy.context.scene
scene.frame_set(scene.frame_current)
scene.frame_set(scene.frame_current + 1)
bpy.context.view_layer.update()
dg = bpy.context.evaluated_depsgraph_get()
dg.update()
arm = bpy.data.objects.get("Armature")
print("RESULT " + json.dumps({
    "marker": open(marker).read().split() if os.path.exists(marker) else None,
    "objects": sorted(o.name for o in bpy.data.objects),
    "bones": [b.name for b in arm.data.bones] if arm else None,
    "texts": [(t.name, t.use_module) for t in bpy.data.texts],
    "drivers": [d.driver.expression for d in (arm.animation_data.drivers if arm and arm.animation_data else [])],
}))
"""


def _env() -> dict:
    env = dict(os.environ)
    parts = [str(REPO / "services" / "renderer"), str(REPO / "proto")]
    if env.get("PYTHONPATH"):
        parts.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(parts)
    return env


def _run(args) -> subprocess.CompletedProcess:
    cmd = [sys.executable, *map(str, args)]
    proc = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, (f"exit {proc.returncode}: {cmd}\n--- stdout ---\n{proc.stdout[-3000:]}"
                                  f"\n--- stderr ---\n{proc.stderr[-3000:]}")
    return proc


def build_canary(folder: Path, mechanisms: str = "text,driver") -> tuple[Path, Path]:
    blend, marker = folder / "canary.blend", folder / "marker.txt"
    _run([CANARY_SCRIPT, "--out", blend, "--marker", marker, "--mechanisms", mechanisms])
    assert blend.is_file()
    assert not marker.exists(), "the canary ran while it was being built"
    return blend, marker


def open_blend(blend: Path, marker: Path, pref: bool, use_scripts) -> dict:
    """Open in a fresh bpy process. use_scripts: True, False or None (argument omitted)."""
    us = "default" if use_scripts is None else ("1" if use_scripts else "0")
    proc = _run(["-c", OPENER, blend, marker, "1" if pref else "0", us])
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"no RESULT line\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    result = json.loads(lines[-1][len("RESULT "):])
    # The file really loaded (so "no marker" cannot come from a failed load).
    assert result["bones"] == ["root", "head", "jaw"], result
    assert "Cube" in result["objects"], result
    return result


@pytest.fixture(scope="module")
def canary(tmp_path_factory):
    """A canary with both mechanisms, built once per module; each test deletes the marker first."""
    return build_canary(tmp_path_factory.mktemp("canary"))


def _fresh(canary):
    blend, marker = canary
    if marker.exists():
        marker.unlink()
    return blend, marker


def test_canary_file_contents(canary):
    blend, marker = _fresh(canary)
    r = open_blend(blend, marker, pref=False, use_scripts=False)
    assert ["canary.py", True] in r["texts"]
    assert len(r["drivers"]) == 1 and "__import__" in r["drivers"][0]


@pytest.mark.parametrize("pref, use_scripts", [(True, True), (False, True), (True, None)],
                         ids=["pref_on-use_scripts_on", "pref_off-use_scripts_on", "pref_on-default"])
def test_canary_fires_when_scripts_allowed(canary, pref, use_scripts):
    blend, marker = _fresh(canary)
    r = open_blend(blend, marker, pref=pref, use_scripts=use_scripts)
    assert r["marker"] is not None, "canary did not run although script execution was allowed"
    assert "text_block" in r["marker"] and "driver" in r["marker"], r["marker"]


@pytest.mark.parametrize("mechanism, line", [("text", "text_block"), ("driver", "driver")])
def test_each_mechanism_fires_alone(tmp_path, mechanism, line):
    blend, marker = build_canary(tmp_path, mechanism)
    r = open_blend(blend, marker, pref=True, use_scripts=True)
    assert r["marker"] is not None and set(r["marker"]) == {line}, r["marker"]


@pytest.mark.parametrize("pref, use_scripts", [(False, False), (True, False), (False, None)],
                         ids=["pref_off-use_scripts_off", "pref_on-use_scripts_off", "pref_off-default"])
def test_canary_silent_when_scripts_disallowed(canary, pref, use_scripts):
    blend, marker = _fresh(canary)
    r = open_blend(blend, marker, pref=pref, use_scripts=use_scripts)
    assert r["marker"] is None and not marker.exists(), f"canary ran: {r['marker']}"


def test_conftest_canary_fixture(canary_blend):
    """The shared tests/conftest.py fixture gives a fresh canary that fires when allowed."""
    blend, marker = canary_blend
    assert not marker.exists()
    assert open_blend(blend, marker, pref=False, use_scripts=False)["marker"] is None
    assert open_blend(blend, marker, pref=True, use_scripts=True)["marker"] is not None
