"""Impact and influence maps render from meshes baked at neutral (impact.freeze): the same pixels as the live
rig, with no rig left to evaluate per render."""

from __future__ import annotations

import json

import pytest

from conftest import REPO, run_python

SCRIPT = REPO / "tests" / "renderer" / "freeze_script.py"


@pytest.mark.parametrize("rig", ["sample", "rigify"])
def test_baked_maps_are_the_live_maps(rig, registered):
    proc = run_python([SCRIPT, registered(rig)], timeout=300)
    out = json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))[len("RESULT "):])
    assert out["lit"] > 1000, out  # the face is in the frame
    assert out["identical"], out
    assert out["armatures_hidden"] and out["modifiers"] == 0, out
