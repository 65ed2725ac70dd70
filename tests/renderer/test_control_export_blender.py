"""Exports of a control rig key its registered controls: an animation of the generated Rigify rig's controls
exported to .blend and re-imported onto the ORIGINAL rig file (the action appended and assigned) reproduces
the face of the rig posed directly (evaluated mesh, 1e-5 face heights). FBX and glTF bake every bone's visual
motion; their controls' curves re-imported onto the original rig are measured, not exact (docs/control_rigs.md):
the test checks they re-import, with an error below the motion between the frames."""

from __future__ import annotations

import json

from conftest import REPO, run_python

SCRIPT = REPO / "tests" / "renderer" / "control_export_script.py"


def test_blend_export_reimports_onto_the_original_rigify_rig(registered, rigify_blend, tmp_path):
    proc = run_python([SCRIPT, registered("rigify"), rigify_blend, tmp_path], timeout=600)
    got = json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))[len("RESULT "):])
    face, err = got["face_height"], got["errors"]
    assert got["motion"] > 0.05 * face, got  # the frames move the face: the comparison compares something
    assert err["blend"] < 1e-5 * face, got
    for fmt in ("fbx", "glb"):
        assert not isinstance(err[fmt], str), got
        assert err[fmt] < got["motion"], got
